"""The service process, without HTTP: real-time engine, registry, lifecycle, Zenoh node,
history, calibrations and schedules (``docs/architecture.md``).

Import the parts from their modules; this package imports nothing on its own, so that
the pure ones (``health``, ``registry``, ``events``, ``store``) stay light.
"""
