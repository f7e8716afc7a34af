"""The real policy writer: an OpenAI-compatible chat-completions client (SPEC sections 2-3, 8).

`HttpPolicyWriter` (async, for the robot services) and `SyncHttpPolicyWriter` (the sync
PolicyWriter protocol, for in-process runs; `complete_all` calls it from N threads) share one
I/O-free core, `ChatCompletionsCall`: it builds the request, classifies what came back and decides
retries as a generator of steps (send attempt n / sleep s); each writer only drives that generator
with its own transport call and sleep.

Transport problems are never raised: an unreachable or broken LLM is a failed call (`text=None`
plus a short `error`) and the robot falls back as SPEC section 2 says. A hostile server is bounded:
an attempt ends `timeout_s` after it started whatever the server does (a server dribbling bytes
is cut off), a body longer than `max_response_bytes` is cut off unread, a body that is not UTF-8
JSON (NaN literals, numbers out of range, nesting past orjson's limit) is a failed attempt whose
error names the cause, and a Retry-After (seconds or an HTTP date) is honoured up to
`max_backoff_s`. Both writers run the same async exchange (the sync one in a private event loop).

The API key is read once, from the environment (`api_key_env`) or a file (`api_key_file`), and
never appears in a repr, a log line, an error string or a response.

The modules: `api_key` (the key, scrubbing, the configuration errors), `outcomes` (steps, attempt
outcomes, attempt records), `reading` (replies, server messages, JSON problems, Retry-After),
`call` (`ChatCompletionsCall`: request, classification, the retry loop) and `writers` (the
exchange and both writers). Import from the package: these names are its interface.
"""

from services.llm_client.call import MAX_DELAY_S
from services.llm_client.outcomes import AttemptRecord
from services.llm_client.writers import HttpPolicyWriter, SyncHttpPolicyWriter

__all__ = ["MAX_DELAY_S", "AttemptRecord", "HttpPolicyWriter", "SyncHttpPolicyWriter"]
