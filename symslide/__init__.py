"""symslide: contact dynamics, tip-over analysis and normal-force control for push-and-slide
aerial robots with non-actuated wheels."""

from .errors import InputError, PlausibilityWarning, RunError, SymslideError
from .geometry import EndEffector, GeometryError, four_wheel, planar_two_wheel, preset, three_wheel
from .stability import ForceAngle, force_angle

__all__ = ["EndEffector", "GeometryError", "planar_two_wheel", "three_wheel", "four_wheel",
           "preset", "ForceAngle", "force_angle", "SymslideError", "InputError", "RunError",
           "PlausibilityWarning"]
__version__ = "0.1.0"
