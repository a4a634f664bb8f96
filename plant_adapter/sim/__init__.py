"""The simulated plant: the reference bench of SCENARIO.md as a physical simulation.

* :mod:`.config` — frozen parameter dataclasses, :func:`reference_bench`;
* :mod:`.valve` — ISO 6358 edges, servovalve and spool model;
* :mod:`.plant` — :class:`SimulatedPlant`, n vectorised runs with mass and energy
  conservation, wall heat exchange, Tustin friction with stiction, sensors;
* :mod:`.fleet` — :class:`PlantFleet`, the same physics for many actuators with
  their own parameters, compiled (Numba), bit for bit the scalar plant's;
* :mod:`.controller` — the plant's own controller: rest, hold, safe hand-back;
* :mod:`.adapter_core` — :class:`SimActuator`, PROTOCOL.md's adapter semantics;
* :mod:`.characterise` — the valve flow bench and the PROTOCOL.md description.

The plant's physics is independent of the service's observer model.
Import from the submodules (``plant_adapter.sim.plant`` etc.); the package
imports nothing itself, so that ``python -m plant_adapter.sim.plant`` (which
prints the real-time factors) runs cleanly.
"""
