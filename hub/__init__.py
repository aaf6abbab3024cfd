"""hub: the MCCT "cloud server" — router, contract, fusion, maps, scenarios and the launcher.

Consumes: every camera's boxes / grids / supplementary boxes (for fusion), map and scenario data files.
Produces: the routed Zenoh network (an embedded router, no external ``zenohd``), the fused scene
(``revisor/scene/obstacles``), the road map for late joiners (``revisor/map``) and, through the launcher,
the whole local fleet.

- ``contract.py``       the integration contract every process imports: keys, codecs, schema version
- ``router.py``         ``revisor hub``: embedded router + map queryable + fusion service
- ``fusion.py``         pure multi-camera fusion (one vehicle seen by several cameras = one obstacle);
  ``fusion_service.py`` runs it in the hub process
- ``maps.py``           road maps as validated data files (``maps/*.json``); ``map_client.py`` fetches them
- ``fleet_scenario.py`` fleet scenarios for ``revisor up`` (``fleet_scenarios/*.json``)
- ``launcher.py``       ``revisor up``: starts and stops every role as its own process group
- ``scenario.py``, ``closed_loop.py``, ``scenario_cli.py``: the paper's section-IV scenarios, in-process
- ``experiments/``      the SUMO traffic-flow experiment (the paper's Table I)
- ``cli.py``            the ``revisor`` command dispatcher
"""
