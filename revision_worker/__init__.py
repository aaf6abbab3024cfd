"""revision_worker: the paper's control revision (section III-B, III-C) and the worker process.

Consumes, per vehicle: the ego state, the planner's nominal command, the obstacles (fused detector boxes +
supplementary boxes from the occupancy grid) and the road. Produces the revised command.

The core is pure and needs no network:

- ``revise(request) -> response``              (``core.py``: the QP of eq. (whole cbf), fail-safe rules)
- ``revise_many(requests) -> responses``       (``batch.py``: the same for a whole fleet, one numpy pass)
- ``barrier.py``  eq. (bf), (d cbf), (fs cbf), (ob fs cons): obstacle barrier and rows
- ``road.py``     eq. (frenet system), (road boundary), (road cons): road-edge rows on curved roads
- ``qp.py``       PIQP dense solver kept per row bucket, set up once and then updated
- ``request.py``  validation of the request dict; ``RevisionParams`` (documented defaults;
  ``Limits`` lives in ``revisor.vehicle``)

``process.py`` is the thin Zenoh process around it (``revisor worker``).
"""

from revision_worker.batch import revise_many
from revision_worker.core import fallback_command, revise
from revision_worker.request import RevisionParams
from revisor.vehicle import Limits

__all__ = ["Limits", "RevisionParams", "fallback_command", "revise", "revise_many"]
