"""Flights planned before take-off: survey lanes, sorties and the plan chosen by simulation."""
