"""The pure core of the paper: world and rollout, policy and prompts, the robot's boundary, UCB and
board, tick-level controllers, learning, the LLM seam and stub, metrics and tables.

No module here does I/O or imports asyncio, Zenoh or httpx (tests/contract/test_layering.py).
"""
