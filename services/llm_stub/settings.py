"""Settings of the HTTP stub LLM server (env prefix `STUB_`, e.g. `STUB_PORT=8001`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from shared.config import PAPER_MODELS
from shared.llm.stub import StubFaults

_Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class StubServerSettings(BaseSettings):
    """How the stub answers. Content faults break the reply text (the parser's problem);
    transport faults break the HTTP exchange (the client's problem)."""

    model_config = SettingsConfigDict(
        env_prefix="STUB_", frozen=True, extra="forbid", use_attribute_docstrings=True
    )

    host: str = "127.0.0.1"
    """Interface to bind."""
    port: int = Field(default=8000, ge=0, le=65535)
    """TCP port (0 = any free port)."""
    seed: int = 0
    """Stub seed for requests that carry no `seed`."""
    faults: str = ""
    """Content fault spec for StubFaults.parse, e.g. `garbage=0.1,python_dict=0.1` or `all=0.05`."""
    latency_ms: float = Field(default=0.0, ge=0.0)
    """Delay slept before every answer."""
    http_429: _Probability = 0.0
    """Probability of a 429 Too Many Requests (with Retry-After: 0)."""
    http_500: _Probability = 0.0
    """Probability of a 500 Internal Server Error."""
    timeout: _Probability = 0.0
    """Probability of sleeping `timeout_sleep_s` before answering (a client timeout, usually)."""
    malformed: _Probability = 0.0
    """Probability of a 200 whose body is not JSON, or JSON without `choices`."""
    timeout_sleep_s: float = Field(default=30.0, ge=0.0)
    """How long a `timeout` fault stalls the answer."""
    api_key: str | None = Field(default=None, repr=False)
    """Require this bearer key (`Authorization: Bearer <key>`), else answer 401; None = open.
    From STUB_API_KEY only: `main` refuses it on the command line."""
    api_key_file: str | None = None
    """Read the required bearer key from this file instead (e.g. a Docker secret)."""
    models: Annotated[list[str], NoDecode] = Field(default_factory=lambda: list(PAPER_MODELS))
    """Model ids listed by GET /v1/models (comma-separated or a JSON list in the environment);
    any requested model name is served regardless unless `strict_models`."""
    strict_models: bool = False
    """Answer a chat completion for a model not in `models` with OpenAI's 404 model_not_found
    (GET /v1/models/{id} always does); off by default: the stub derives a personality for any name."""
    response_format: Literal["honour", "ignore"] = "honour"
    """Whether a request's response_format (json_object, json_schema) gets pure JSON: `honour` for
    every client, `ignore` for none (the habitual reply, as before). See `llm_stub.formats`."""

    @field_validator("faults")
    @classmethod
    def _check_faults(cls, value: str) -> str:
        StubFaults.parse(value)  # a bad spec fails at start-up, naming the bad part
        return value

    @field_validator("models", mode="before")
    @classmethod
    def _split_models(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @property
    def stub_faults(self) -> StubFaults:
        return StubFaults.parse(self.faults)

    def required_key(self) -> str | None:
        """The bearer key clients must send (api_key, else the api_key_file's stripped text)."""
        if self.api_key:
            return self.api_key
        if self.api_key_file:
            return Path(self.api_key_file).expanduser().read_text(encoding="utf-8").strip() or None
        return None
