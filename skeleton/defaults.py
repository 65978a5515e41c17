"""The avatar's defaults when nothing else is said: the live pose service and re-estimation share them."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy comes with the body model: not imported by who only needs the constants
    from margsuit.skeleton.body import BodyModel

DEFAULT_HEIGHT_M = 1.75  # m, the wearer's height when no body model is given
DEFAULT_ROOT = "feet"  # the root placed by foot contact (skeleton.posture.ROOTS)


def default_body() -> BodyModel:
    """The body model of a wearer of DEFAULT_HEIGHT_M."""
    from margsuit.skeleton.body import BodyModel

    return BodyModel.from_height(DEFAULT_HEIGHT_M)
