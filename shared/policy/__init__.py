"""The schema-bounded policy: its fields, sanitizer and regional rule (`schema`), recovering a policy
from an LLM reply (`parsing`) and the prompts that ask for one (`prompts`)."""
