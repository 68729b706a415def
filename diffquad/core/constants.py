"""Physical constants (SI units). World frame z up: gravity is (0, 0, −GRAVITY)."""

GRAVITY = 9.81  # m/s², standard value used by the paper's code and RotorPy
