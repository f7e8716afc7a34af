"""The in-process stub LLM gives the same text in separate Python processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from shared.llm.stub import (
    StubFaults,
    stub_reply,
)
from tests.helpers import context_messages, refine_context


def test_same_text_across_processes() -> None:
    code = (
        "import json, sys\n"
        "from shared.llm.stub import stub_reply, StubFaults\n"
        "msgs = json.loads(sys.argv[1])\n"
        "faults = StubFaults.parse('all=0.2')\n"
        "sys.stdout.write(stub_reply(11, 'Llama-3.3-70B-Instruct', msgs, faults))\n"
    )
    msgs = context_messages(refine_context("HYBRID_WITH_BEST"))
    outs = set()
    for hash_seed in ("1", "12345"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        run = subprocess.run(
            [sys.executable, "-c", code, json.dumps(msgs)],
            capture_output=True,
            text=True,
            env=env,
            check=True,
        )
        outs.add(run.stdout)
    assert outs == {stub_reply(11, "Llama-3.3-70B-Instruct", msgs, StubFaults.parse("all=0.2"))}
