"""Physical constants (SI units). World frame z up: gravity is (0, 0, −GRAVITY)."""

GRAVITY = 9.81  # m/s², standard value used by the paper's code and RotorPy
#: std of the Gaussian noise the paper's code adds to the rotor speeds every control period, rad/s (the `paper`
#: evaluation setting and the training-time randomisation both use it)
PAPER_MOTOR_NOISE = 50.0
