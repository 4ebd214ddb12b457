"""The road: net geometry and sources, the lane-centre path read from a SUMO net, the
manoeuvre offsets and speed profile of the ego's course, and the drivable span along it."""
