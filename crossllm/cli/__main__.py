"""`python -m crossllm.cli` is the `crossllm` command (as `python -m crossllm` is)."""

from crossllm.cli import main

main()
