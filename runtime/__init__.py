"""The runtime: the control tick, the fixed-rate loop and its clocks, backends, the policy interface, recorder.

The tick's path, in five files: :mod:`tether.runtime.loop` (the loop around it) ->
:mod:`tether.runtime.tick` (read -> policy -> safety -> write, then monitor and record) ->
:mod:`tether.safety.layer` (the filter) -> :mod:`tether.runtime.mujoco_backend` or
:mod:`tether.runtime.can.backend` (read and write) -> :mod:`tether.runtime.recorder` (the record).

- :mod:`tether.runtime.tick`: ``ControlTick`` and its ``Bookkeeping``, the stage names and their order
- :mod:`tether.runtime.loop`: ``ControlLoop``, ``RealTimeClock``, ``SimulatedClock``, ``RunSummary``
- :mod:`tether.runtime.backend`: the ``Backend`` interface, ``JointState``, ``BackendFault``
- :mod:`tether.runtime.mujoco_backend`: ``MujocoTwin`` and its ``Perturbations``
- :mod:`tether.runtime.policy`: the ``Policy`` interface and its ``Observation`` (the built-ins and trained
  policies are in :mod:`tether.policies`)
- :mod:`tether.runtime.recorder` / :mod:`tether.runtime.recording`: Rerun recordings, written and read back
- :mod:`tether.runtime.monitor`: the independent violation monitor (the guarantee checked in MuJoCo's own
  state); :mod:`tether.runtime.fuzz`: the attack campaign of ``tether fuzz`` (attacks run through the tick
  on the twin). Both need the MuJoCo twin, so they live here, above :mod:`tether.safety`.
- :mod:`tether.runtime.can`: CAN protocol
- :mod:`tether.runtime.can.backend`: ``CanBackend`` (MIT actuators); :mod:`tether.runtime.can.hil`:
  ``HilSimulator`` (simulated actuators on the bus) and ``Faults``

Nothing is imported here: the modules pull in MuJoCo and Rerun, and ``tether --help`` must stay instant.
"""
