"""`python -m crossllm` is the `crossllm` command."""

from crossllm.cli import main

main()
