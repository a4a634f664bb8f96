"""One router per resource (actuators, checks, schedule, system)."""
