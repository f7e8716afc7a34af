"""`crossllm view`: a live page of one run in the browser, bridged from Zenoh over Server-Sent Events.

`state` folds the run's messages into a bounded state (pure), `bridge` follows the run on the bus,
`server` serves the page (`static/`: plain HTML, CSS and JavaScript, no build step, nothing from a
CDN), `/health`, `/state` and the `/events` stream, `cli` is the `view` command.
"""

__all__: list[str] = []  # the public names are in the modules named above
