"""The robots and their drifts: the task interface, the point masses, the legged robots and their
MJCF models, robots of one's own declared in YAML, the drift schedules, and the registry that
names them. The bottom layer: imports nothing else of cospa_core.
"""
