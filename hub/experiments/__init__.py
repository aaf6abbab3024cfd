"""hub.experiments: the paper's experiments, run in-process.

``revisor experiment sumo``: the continuous traffic-flow test of Table I. Consumes the SUMO network
sources in ``sumo_net/`` (built with netconvert at run time), SUMO's driver model as the planning
backbone, ``perception_bridge.supplement`` for the perception conversion, ``revision_worker.revise``
for the revision and ``vehicle_agents.dynamics`` for the ego's motion. Produces per-run results and the
accident / at-fault table with and without revision (``hub.experiments.cli``). The fault rule is in
:mod:`revisor.fault`; the loop, the perception and the aggressive traffic in
:mod:`hub.experiments.sumo_run`.
"""
