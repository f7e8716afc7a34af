"""`python -m crossllm.testing.nemesis.flood`: see the package docstring."""

from crossllm.testing.nemesis.flood.cli import main

main()
