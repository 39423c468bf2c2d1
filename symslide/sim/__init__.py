"""The simulator: complementarity contact, plants, low-level system, sensors, scenarios, MuJoCo peers."""
