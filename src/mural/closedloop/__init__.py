"""Closed-loop driving: an ego vehicle, a tracker and a planner around a detector in the
simulator (MURAL, "Closed-loop evaluation"). :mod:`mural.closedloop.loop` runs one drive."""
