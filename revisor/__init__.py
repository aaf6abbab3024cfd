"""revisor: the ground floor every role stands on. It imports no role package.

What every process shares, defined once:

- ``contract.py``       the wire contract: key expressions in flow order, the JSON and array codecs, the
  schema version, the revision modes
- ``messages.py``       the typed wire messages (state, nominal, revised, control, array metadata), decoded
  strictly at the edge
- ``geometry.py``       the one box type (``BOX_COLUMNS``), rectangle corners, polygons, overlap, the
  barrier ellipse's axes of eq. (bf)
- ``reference_path.py`` ``ReferencePath``: polyline centerlines with smoothed heading and curvature, Frenet
  projection (eq. (frenet system))
- ``vehicle.py``        ``VehicleParams`` and ``Limits``: vehicle shape and actuator bounds
- ``datafile.py``       strict reading of data files (unknown keys rejected with their path)
- ``maps/``             road maps as data files, their loader and their generator
- ``fleet_scenarios/``  fleet scenarios for ``revisor up`` as data files and their loader
- ``transport.py``      Zenoh configs (router, client), shared CLI flags, role start-up;
  ``map_client.py`` fetches the map from the hub

Nothing here loads PIQP or viser; only ``transport.py`` and ``map_client.py`` import zenoh.
"""
