"""hub: the MCCT "cloud server" and everything that starts and exercises the whole fleet. Top layer.

Nothing imports ``hub``; it may import every role (it runs them). The cloud server proper:

- ``router.py``         ``revisor hub``: embedded Zenoh router + map queryable + fusion service
- ``fusion.py``         pure multi-camera fusion (one vehicle seen by several cameras = one obstacle)
- ``fusion_policy.py``  pure: which camera frames make a scene, when to fuse, what is stale
- ``fusion_service.py`` the thin Zenoh node: subscribe, ask the policy, fuse, publish

What starts and exercises the fleet:

- ``launcher.py``       ``revisor up``: starts and stops every role as its own process group
- ``scenario.py``, ``closed_loop.py``, ``scenario_cli.py``: the paper's section-IV scenarios, in-process
- ``experiments/``      the SUMO traffic-flow experiment (the paper's Table I)
- ``cli.py``            the ``revisor`` command dispatcher

Consumes: every camera's boxes / grids / supplementary boxes (for fusion), map and scenario data files.
Produces: the routed Zenoh network (an embedded router, no external ``zenohd``), the fused scene
(``revisor/scene/obstacles``), the road map for late joiners (``revisor/map``) and, through the launcher,
the whole local fleet.
"""
