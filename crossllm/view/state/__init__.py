"""What the live view knows about one run: the bus's messages folded into a bounded state.

Pure: no asyncio, no Zenoh, no HTTP. The bridge hands every validated message (the models of
`contracts/messages.py`, decoded by the bus) to `ViewState.apply`; every browser holds a `Cursor`
whose `diff` is what that browser has not seen yet. A browser's memory on the server is its cursor
(section versions and, per robot, how much of the trail it has), never a queue of messages: a slow
browser gets the newest state when it reads again, every update in between coalesced.

Everything is bounded: robots (the roster, at most MAX_ROBOTS), rounds (MAX_ROUNDS, oldest dropped),
trail points per robot (TRAIL_POINTS, decimated), recent LLM calls, remembered row ids, services and
presence entries, and every text field (TEXT_CAP). A message that does not fit the run (a robot not
in the roster, a payload robot id that is not its key's, a round past K) is counted through
`reject` and changes nothing.

Phases shown: `idle` (nothing seen yet), `joining` (the world waits for its participants),
`boundary` (the LLM calls writing the next policies), `running` (a round's ticks), `committing`
(a round is over, metrics stores it), `finishing` (every round over, exports being written),
`done`, `failed`, `stopped`.

The modules: `bounds` (the limits, `text`, `decimate`, `heading_of`), `tables` (`RobotView`,
`Cell`), `core` (the fields and shared bookkeeping), one per sender of messages (`world`, `robots`,
`board`: the handlers, as classes `ViewState` combines) and `browsers` (`ViewState`, its sections,
`Cursor`). Import from the package: these names are its interface.
"""

from crossllm.view.state.browsers import Cursor, ViewState

__all__ = ["Cursor", "ViewState"]
