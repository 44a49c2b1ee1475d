"""Domain errors of the core. The web layer maps every one of them to a 4xx answer."""


class DomainError(ValueError):
    """Bad input to the core; the message names the field and the expected form."""


class InvalidScan(DomainError):
    """A scan file or volume that cannot become a point cloud."""


class InvalidPath(DomainError):
    """A screw path or drill that makes no geometric sense (zero length, NaN, D <= 0...)."""


class InvalidParameters(DomainError):
    """Material, simulation or recognition parameters out of their domain."""


class InvalidSample(DomainError):
    """A live wrench sample that cannot be accepted (missing field, NaN, time going backwards)."""
