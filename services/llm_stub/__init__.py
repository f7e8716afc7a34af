"""The HTTP stub LLM: an OpenAI-compatible chat-completions server answering with the deterministic
stub (`crossllm.shared.llm.stub.stub_reply`), with seeded content and transport fault injection.

`python -m crossllm.services.llm_stub` serves it; settings come from STUB_* environment variables.
"""

from crossllm.contracts.http import ATTEMPT_HEADER
from crossllm.services.llm_stub.app import (
    BadRequest,
    ChatRequest,
    create_app,
    parse_chat_request,
)
from crossllm.services.llm_stub.server import background_server, main, serve
from crossllm.services.llm_stub.settings import StubServerSettings
from crossllm.services.llm_stub.transport import TRANSPORT_FAULTS, TransportFault, pick_transport_fault

__all__ = [
    "ATTEMPT_HEADER",
    "TRANSPORT_FAULTS",
    "BadRequest",
    "ChatRequest",
    "StubServerSettings",
    "TransportFault",
    "background_server",
    "create_app",
    "main",
    "parse_chat_request",
    "pick_transport_fault",
    "serve",
]
