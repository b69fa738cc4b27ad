"""The recording's drawing of a run's environment (issue 16): obstacles, walls and the
target's path, logged once (static) under ``/world`` so the blueprint's flock view shows them.

======================  =============================================================
entity                  content
======================  =============================================================
``/world/obstacles``    every sphere (a disc's outline in 2D, an ellipsoid in 3D) and
                        segment (a line strip as thick as the capsule), grey
``/world/walls``        every wall: a 400 m line (2D) or a cross of two (3D) in its plane
``/world/target_path``  x_r(t) over the run, sampled every 0.5 s (runs with a target)
======================  =============================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import rerun as rr

from protocol.environment import Segment, Sphere, Wall
from runconfig.run import RunConfig

GREY = (120, 120, 120)
WALL_HALF_LENGTH = 200.0  # m
PATH_EVERY = 0.5  # s between two samples of the target's path


def _circle(centre: tuple[float, ...], radius: float, m: int = 64) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, m + 1)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)


def _tangents(normal: np.ndarray) -> list[np.ndarray]:
    """Unit vectors spanning the plane orthogonal to ``normal`` (one in 2D, two in 3D)."""
    if normal.size == 2:
        return [np.array([-normal[1], normal[0]])]
    pick = np.eye(3)[int(np.argmin(np.abs(normal)))]
    t1 = np.cross(normal, pick)
    t1 /= np.linalg.norm(t1)
    return [t1, np.cross(normal, t1)]


def log_environment(rec: rr.RecordingStream, config: RunConfig) -> None:
    """Log the obstacles, walls and target path of ``config`` as static entities."""
    env, dim = config.environment, config.dim
    strips: type[Any] = rr.LineStrips3D if dim == 3 else rr.LineStrips2D
    lines, radii, walls = [], [], []
    spheres = [ob for ob in env.obstacles if isinstance(ob, Sphere)]
    for ob in env.obstacles:
        if isinstance(ob, Sphere) and dim == 2:
            lines.append(_circle(ob.centre, ob.radius))
            radii.append(0.15)
        elif isinstance(ob, Segment):
            lines.append(np.array([ob.a, ob.b]))
            radii.append(ob.radius)
        elif isinstance(ob, Wall):
            p, nrm = np.asarray(ob.point), np.asarray(ob.normal)
            for t in _tangents(nrm):
                walls.append(np.array([p - WALL_HALF_LENGTH * t, p + WALL_HALF_LENGTH * t]))
    if lines:
        rec.log("/world/obstacles", strips(lines, radii=radii, colors=[GREY]), static=True)
    if dim == 3 and spheres:
        rec.log(
            "/world/obstacles/spheres",
            rr.Ellipsoids3D(
                centers=[s.centre for s in spheres],
                half_sizes=[(s.radius,) * 3 for s in spheres],
                colors=[GREY],
            ),
            static=True,
        )
    if walls:
        rec.log("/world/walls", strips(walls, radii=[0.2], colors=[GREY]), static=True)
    if env.target is not None:
        ts = np.arange(0.0, config.duration + PATH_EVERY / 2, PATH_EVERY)
        path = np.array([env.target.at(float(t), dim)[0] for t in ts])
        rec.log("/world/target_path", strips([path], radii=[0.1], colors=[(0, 0, 0)]), static=True)
