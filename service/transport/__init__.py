"""Everything of the service that speaks Zenoh.

* :mod:`.keys` — PROTOCOL.md key expressions with configurable prefixes;
* :mod:`.zenoh_config` — a ``zenoh.Config`` from a JSON5 file plus the usual overrides;
* :mod:`.zenoh_link` — :class:`~.zenoh_link.ZenohLink`, the networked
  :class:`service.link.ActuatorLink`.

The estimator core (``service.core``) never imports from here.
"""
