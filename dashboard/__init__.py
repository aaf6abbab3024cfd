"""dashboard: the viser web dashboard, a pure consumer of the fleet (``revisor dashboard``).

Consumes (all read-only, latest value only): ``revisor/vehicle/*/state``, ``.../cmd/nominal``,
``.../cmd/revised`` (every one, for the rates), ``revisor/perception/*/boxes|grid|supplementary``,
``revisor/scene/obstacles``, ``revisor/status/worker/mode`` and the road map (queried from the hub's
``revisor/map`` queryable). Zenoh callbacks only store the newest payload; a render thread turns them into
browser updates, so a slow browser can never delay a command.

Produces: a web page (viser; 127.0.0.1, port ``--port``, the bound URL printed) with the top-down scene
(road edges, lane lines, virtual boundaries, debris; every vehicle as an oriented box with its id coloured
by status passthrough / revised / fallback / watchdog / no command; detector boxes as outlines,
supplementary boxes highlighted, occupancy grids as textures, nominal and revised commands as arrows — the
tip is where the vehicle would be in 1 s holding that command — and the h = 0 barrier outlines around the
selected vehicle), panels (fleet, selected vehicle, live plots), and these control messages (BLOCK,
real-time priority: the only things it publishes besides its liveliness token):
``revisor/control/worker/mode`` ``{"mode"}`` and ``revisor/control/sim`` ``{"command": "pause"|"resume"}``
/ ``{"command": "disturb", "vehicle", "kind": "brake"|"cut_in"}``. "Save replay" writes the last N seconds
as one self-contained HTML file (viser's scene serializer) under ``--replay-dir``.

Parameters (``revisor dashboard --help``): ``--connect ENDPOINT``, ``--host`` (127.0.0.1), ``--port``
(8080; 0 = any free port), ``--rate-hz`` (20, scene updates), ``--grid-hz`` (5, grid textures),
``--replay-dir`` (./replays), ``--select ID``, ``--duration S``. The model's ``stale_s`` (1 s: older
states are hidden, older commands shown as "no command") and ``window_s`` (5 s: rates and latency p99).

Modules: ``model.py`` (pure scene model and statistics), ``barrier_outline.py`` (pure, eq. (bf) outline
from the revision core's ellipse axes), ``render.py`` (viser scene + GUI), ``app.py`` (the process).
"""
