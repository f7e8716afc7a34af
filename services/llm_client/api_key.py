"""The endpoint's API key: read once (environment or file), never shown (scrubbed from any text),
and the errors of a client that cannot be built."""

from __future__ import annotations

import os
from pathlib import Path

from shared.config import LlmEndpoint

MAX_KEY_FILE_BYTES = 64 * 1024


class LlmClientError(ValueError):
    """A client that cannot be built (configuration); transport failures are never raised."""


class MissingApiKey(LlmClientError):
    """The endpoint's API-key source (environment variable or file) is unset, empty or unusable."""


def read_api_key(endpoint: LlmEndpoint) -> str | None:
    """The key from os.environ[endpoint.api_key_env] or the file endpoint.api_key_file, or None
    when neither is configured. No message ever quotes the key (or any part of the file)."""
    if endpoint.api_key_env:
        name = endpoint.api_key_env
        value = os.environ.get(name, "").strip()
        where = f"environment variable {name} (api_key_env)"
    elif endpoint.api_key_file:
        path = Path(endpoint.api_key_file).expanduser()
        where = f"api_key_file {path}"
        value = _read_key_file(endpoint, path, where)
    else:
        return None
    if not value:
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} is not set or empty")
    if not value.isprintable() or not value.isascii():
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: {where} holds characters that cannot go into an "
            "HTTP header (the key must be one line of printable ASCII)"
        )
    return value


def _read_key_file(endpoint: LlmEndpoint, path: Path, where: str) -> str:
    try:
        with path.open("rb") as handle:
            raw = handle.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} cannot be read ({reason})") from None
    if len(raw) > MAX_KEY_FILE_BYTES:
        raise MissingApiKey(
            f"LLM endpoint {endpoint.base_url}: {where} is larger than {MAX_KEY_FILE_BYTES} bytes: not a key"
        )
    try:
        return raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise MissingApiKey(f"LLM endpoint {endpoint.base_url}: {where} is not UTF-8 text") from None


SCRUB_MIN_RUN = 8
"""A run of this many consecutive characters of the key is masked too (a server echoing a part)."""


def scrub_secret(text: str, secret: str, min_run: int = SCRUB_MIN_RUN) -> str:
    """`text` with every occurrence of `secret`, and of any `min_run` consecutive characters of it
    (so a truncated or partly masked echo), replaced by `***`."""
    if not secret or not text:
        return text
    run = min(min_run, len(secret))
    hidden = [False] * len(text)
    for i in range(len(secret) - run + 1):
        piece = secret[i : i + run]
        at = text.find(piece)
        while at != -1:
            hidden[at : at + run] = [True] * run
            at = text.find(piece, at + 1)
    out: list[str] = []
    for i, ch in enumerate(text):
        if not hidden[i]:
            out.append(ch)
        elif i == 0 or not hidden[i - 1]:
            out.append("***")
    return "".join(out)
