"""Device models driven by the IPMC strip, and their design tools."""

from .strip import STATIC_OUTPUTS, StaticResponse, StripActuator
