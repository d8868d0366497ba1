"""The runtime: the fixed-rate control loop and its clocks, backends, the policy interface, recorder.

- :mod:`tether.runtime.loop`: ``ControlLoop``, ``RealTimeClock``, ``SimulatedClock``, ``RunSummary``
- :mod:`tether.runtime.backend`: the ``Backend`` interface, ``JointState``, ``BackendFault``
- :mod:`tether.runtime.mujoco_backend`: ``MujocoTwin`` and its ``Perturbations``
- :mod:`tether.runtime.policy`: the ``Policy`` interface and its ``Observation`` (the built-ins and trained
  policies are in :mod:`tether.policies`)
- :mod:`tether.runtime.recorder` / :mod:`tether.runtime.recording`: Rerun recordings, written and read back
- :mod:`tether.runtime.monitor`: the independent violation monitor; :mod:`tether.runtime.can`: CAN protocol
- :mod:`tether.runtime.can.backend`: ``CanBackend`` (MIT actuators); :mod:`tether.runtime.can.hil`:
  ``HilSimulator`` (simulated actuators on the bus) and ``Faults``

Nothing is imported here: the modules pull in MuJoCo and Rerun, and ``tether --help`` must stay instant.
"""
