"""The robot service (moved from services/robot.py; split into one-screen modules next)."""

from services.robot.service import (
    RESEND_S,
    Outbox,
    RobotService,
    claim_slot,
    journaled,
    main,
    parse_slots,
    serve,
    several,
)

__all__ = [
    "RESEND_S",
    "Outbox",
    "RobotService",
    "claim_slot",
    "journaled",
    "main",
    "parse_slots",
    "serve",
    "several",
]
