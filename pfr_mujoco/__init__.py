"""pfr-mujoco: a MuJoCo physics-validation testbed for the PFR-BPPS emergency path planner."""

__version__ = "0.1.0"
