"""One composite robot (`agent`), its round boundary (`boundary`), UCB1 over refinement modes (`ucb`)
and the shared board it reads and writes (`board`)."""
