"""`python -m crossllm.view` is `crossllm view`."""

from crossllm.view.cli import view

view()
