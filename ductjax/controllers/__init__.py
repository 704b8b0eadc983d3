"""Controllers by name. Adding one is adding a module with a :class:`Controller` and an entry
in :data:`CONTROLLERS`; the rollout needs no change."""

from ductjax.controllers.backstepping import backstepping
from ductjax.controllers.backstepping_ipd import backstepping_ipd
from ductjax.controllers.base import ControlInfo, Controller

CONTROLLERS: dict[str, Controller] = {
    "backstepping": backstepping,
    "backstepping_ipd": backstepping_ipd,
}

__all__ = ["CONTROLLERS", "Controller", "ControlInfo", "backstepping", "backstepping_ipd"]
