"""vehicle_agents: the simulated mini-vehicles and their planning backbones.

Consumes: each vehicle's revised command (``revisor/vehicle/{id}/cmd/revised``), the fused scene and the
states of the vehicles in the same process (what a built-in planner sees of its neighbours), simulation
control (pause, disturbances).
Produces: each vehicle's true state (``.../state``, ~50 Hz) and its planner's nominal command
(``.../cmd/nominal``, 20 Hz).

- ``dynamics.py``  the one vehicle model: the paper's kinematic bicycle with actuator lag and limits
- ``planners.py``  the one set of planners: IDM-like lane following blind to cut-ins, pure pursuit
- ``disturbances.py`` the one library of scripted disturbances (brake, cut_in, swerve): what a disturbing
  vehicle wants at a time (lateral target offset, forced acceleration, look-ahead, over?); pure. The fleet's
  agents and the in-process scenarios (``hub.closed_loop``) both run it
- ``agent.py``     one vehicle: planner, scripted disturbances, command intake, 200 ms watchdog (pure)
- ``group.py``     the agents of one process stepped, planned and described in one vectorised pass (the
  same results, bit for bit, as one by one)
- ``process.py``   ``revisor vehicles``: a group of agents in one process over Zenoh

Parameters: ``revisor.vehicle.VehicleParams`` (shape, actuator limits, lag; ``.scaled()`` for 1:10 minis) and
``planners.IdmParams``; the fleet scenario file chooses them per vehicle.
"""
