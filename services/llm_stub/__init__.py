"""The HTTP stub LLM: an OpenAI-compatible chat-completions server answering with the deterministic
stub (`shared.llm.stub.stub_reply`), with seeded content and transport fault injection.

It speaks what the official `openai` client expects: /v1/models and /v1/models/{id}, completions
and their `stream=True` Server-Sent Events (`streaming`), `response_format` json_object and
json_schema as pure JSON (`formats`), usage counts and OpenAI-shaped errors (`app`).
`python -m services.llm_stub` serves it; its settings (`StubServerSettings`) come from its options
or their STUB_* environment variables.
"""

from contracts.http import ATTEMPT_HEADER
from services.llm_stub.app import (
    SYSTEM_FINGERPRINT,
    BadRequest,
    ChatRequest,
    create_app,
    parse_chat_request,
)
from services.llm_stub.formats import ResponseFormat, json_content
from services.llm_stub.server import background_server, main, serve
from services.llm_stub.settings import StubServerSettings
from services.llm_stub.transport import TRANSPORT_FAULTS, TransportFault, pick_transport_fault

__all__ = [
    "ATTEMPT_HEADER",
    "SYSTEM_FINGERPRINT",
    "TRANSPORT_FAULTS",
    "BadRequest",
    "ChatRequest",
    "ResponseFormat",
    "StubServerSettings",
    "TransportFault",
    "background_server",
    "create_app",
    "json_content",
    "main",
    "parse_chat_request",
    "pick_transport_fault",
    "serve",
]
