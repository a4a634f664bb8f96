"""``/api/v1/fleet``: which instances of the fleet answer now."""

from __future__ import annotations

from fastapi import APIRouter

from ...port import Coverage, FleetAware
from ..deps import CtxDep, ReadAccess
from ..errors import error_responses
from ..schemas import FleetOut
from ..strict import StrictJsonRoute
from ..views import API_PREFIX, fleet_out

__all__ = ["router"]

router = APIRouter(
    route_class=StrictJsonRoute,
    prefix=f"{API_PREFIX}/fleet",
    tags=["system"],
    dependencies=[ReadAccess],
)


@router.get("", response_model=FleetOut, operation_id="fleet-get", responses=error_responses(401))
def get_fleet(ctx: CtxDep) -> FleetOut:
    """Ask every instance of the fleet now: who answered, who did not (within the fleet's
    ``timeout_s``). A service on its own is a fleet of one."""
    port = ctx.port
    cov = port.fleet() if isinstance(port, FleetAware) else Coverage((port.instance,), ())
    out = fleet_out(cov)
    assert out is not None
    return out
