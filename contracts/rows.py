"""Identity of a row-carrying message: what metrics acknowledges and a robot re-sends.

The id is derived from the row's own key fields (the metrics store's primary keys), so a
re-sent row has the id of the original and storing it twice is a no-op.
"""

from __future__ import annotations

from contracts import messages as m

RowMessage = m.TickBatch | m.RecordRow | m.LlmCallRow | m.RoundSummaryMsg


def row_id(msg: RowMessage) -> str:
    """`ticks/3`, `record/3`, `summary/3`, `llm/3/boundary`, `llm/3/tick/17`."""
    if isinstance(msg, m.TickBatch):
        return f"ticks/{msg.round}"
    if isinstance(msg, m.RecordRow):
        return f"record/{msg.round}"
    if isinstance(msg, m.RoundSummaryMsg):
        return f"summary/{msg.round}"
    if msg.tick is None:
        return f"llm/{msg.round}/boundary"
    return f"llm/{msg.round}/tick/{msg.tick}"


def row_round(row: str) -> int:
    """The round a row id belongs to (the round whose commit needs it)."""
    return int(row.split("/")[1])


def columns(model: type[m.Message]) -> tuple[str, ...]:
    """A row model's fields in declaration order, schema_version aside: the columns of its export
    (SPEC section 9). The models are the one place the columns are written."""
    return tuple(name for name in model.model_fields if name != "schema_version")
