"""The HTTP routes, one module per resource; `ROUTERS` is what the app mounts, in order.

Starlette matches a request against the routes in order, so the predict routes (the hot path)
come first."""

from service.routes import datasets, jobs, meshes, models, ops, predict, scenes, sweeps

__all__ = ["ROUTERS"]

ROUTERS = tuple(
    module.router for module in (predict, scenes, datasets, meshes, jobs, models, ops, sweeps)
)
