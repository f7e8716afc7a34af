"""TensorBoard: real event files under `<run>/tensorboard/`, written by the `tensorboard`
package's own EventFileWriter and protos, no network and no TensorFlow.

Why this writer: tensorboardX imports torch whenever torch is installed (here it is: 15-20 s on a
busy host, inside the metrics service's start), and torch.utils.tensorboard needs both torch and
the tensorboard package. The tensorboard package alone writes the files (~1.5 s to import), is
what reads them back (EventAccumulator) and what shows them (`tensorboard --logdir`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

DIR = "tensorboard"


class TensorBoardTracker:
    name = "tensorboard"

    def __init__(self, run_dir: Path, run_id: str) -> None:
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self.writer = EventFileWriter(str(run_dir / DIR), flush_secs=5, filename_suffix=".crossllm")
        self.run_id = run_id

    def _add(self, step: int, summary: Any) -> None:
        from tensorboard.compat.proto import event_pb2

        self.writer.add_event(event_pb2.Event(wall_time=time.time(), step=step, summary=summary))

    def log_params(self, params: Mapping[str, str | int | float | bool]) -> None:
        """The HParams plugin's session record (its dashboard lists the run's configuration)."""
        from tensorboard.plugins.hparams import summary_v2

        self._add(0, summary_v2.hparams_pb(dict(params), trial_id=self.run_id))

    def log_round(self, step: int, scalars: Mapping[str, float]) -> None:
        from tensorboard.compat.proto import summary_pb2

        values = [summary_pb2.Summary.Value(tag=tag, simple_value=float(v)) for tag, v in scalars.items()]
        self._add(step, summary_pb2.Summary(value=values))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
