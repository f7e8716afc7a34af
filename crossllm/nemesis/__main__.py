"""`python -m crossllm.nemesis`: see the package docstring."""

from crossllm.nemesis import main

main()
