"""The LLM as the core sees it: requests, replies and the policy-writer seam (`writers`), recorded
replies for re-execution (`recorded`) and the deterministic stub LLM (`stub`)."""
