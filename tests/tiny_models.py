"""Tiny sizes shared by the tests (one place, as in LeRobot plugin test suites)."""

TINY_CEREBRUM_IMAGE_SIZE = (64, 64)
"""Cerebrum input size in tests: one 2x2 group of 16-pixel patches -> 4 vision tokens per view."""

EMBEDDED_NUM_LAYERS = 6
EMBEDDED_HIDDEN_SIZE = 64
