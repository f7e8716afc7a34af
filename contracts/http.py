"""The HTTP vocabulary shared by the LLM client and the HTTP stub LLM (no wire models here).

Only the names both sides must agree on; the OpenAI-compatible bodies themselves are not ours.
"""

from __future__ import annotations

from typing import Final

ATTEMPT_HEADER: Final = "x-crossllm-attempt"
"""Request header carrying the client's attempt number (0 = first try); the stub keys its transport
faults on it, so a retried request meets a different fault than the first one."""
