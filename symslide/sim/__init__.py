"""The simulator: complementarity contact, plants, low-level system, sensors, scenarios, MuJoCo peers."""

__all__: list[str] = []
