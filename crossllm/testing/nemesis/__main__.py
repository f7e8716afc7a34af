"""`python -m crossllm.testing.nemesis`: see the package docstring."""

from crossllm.testing.nemesis import main

main()
