"""Tick-level control: the controllers (`controllers`: regional rule, DQN; `tick_llm`: the LLM picks
every action), the DQN state encoding (`encoding`) and the rewards (`rewards`)."""
