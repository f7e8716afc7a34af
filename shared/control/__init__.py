"""Tick-level control: the Controller protocol and its value types (`types`), the controllers
(`controllers`: regional rule, DQN; `tick_llm`: the LLM picks every action), the one factory that
picks a configuration's controller (`factory`), the DQN state encoding (`encoding`) and the
rewards (`rewards`)."""
