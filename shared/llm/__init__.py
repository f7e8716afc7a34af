"""The LLM as the core sees it: requests, replies and the policy-writer seam (`writers`), recorded
replies for re-execution (`recorded`) and the deterministic stub LLM (`stub`)."""

__all__: list[str] = []  # the public names are in the modules named above
