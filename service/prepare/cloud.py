"""The first step of a reconstruction: a checked cloud in the model frame, ready to encode."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from surfr.core.features import Normalisation
from surfr.errors import InputError
from surfr.options import PrepareOptions, TileOptions
from surfr.prepare import denoise, outliers
from surfr.prepare.checks import MIN_POINTS, check_points
from surfr.scene.plan import TilePlan, plan_tiles

log = logging.getLogger("surfr.prepare")


@dataclass(frozen=True)
class PreparedCloud:
    """A cloud ready to encode: in one cube, model-frame float32 points [P, 3] and the frame
    they were fitted in; in tiles (``plan``), the input-frame float64 points. ``outliers``
    counts the input points left out as strays."""

    points: np.ndarray
    outliers: int
    kept: np.ndarray | None = None
    """Boolean [input points]: those ``points`` holds (None: all)."""
    plan: TilePlan | None = None
    model_points: np.ndarray | None = None
    normalisation: Normalisation | None = None


def prepare_cloud(points: object, options: PrepareOptions, tiles: TileOptions,
                  workers: int = 1) -> PreparedCloud:
    """Check the cloud (InputError if bad), leave out stray points far from its main body, and
    either plan its tiles (``surfr.scene.plan``) or fit the model frame to it and move a dense
    noisy cloud's points onto their local planes (``options``; ``workers``: threads of the
    neighbour searches)."""
    points = check_points(points)
    stray = outliers.find_outliers(points, options, workers)
    left_out = int(stray.sum())
    if left_out:
        points = points[~stray]
        log.info("left out %d of %d points as outliers (farther than %g spacings from the "
                 "cloud's main body)", left_out, len(stray), options.keep_spacings)
        if len(points) < MIN_POINTS:
            raise InputError(f"only {len(points)} of {len(stray)} points lie together (the rest "
                             f"are scattered far apart); at least {MIN_POINTS} are needed")
    plan = plan_tiles(points, tiles, workers)
    if plan is not None:
        return PreparedCloud(points=points, outliers=left_out, plan=plan,
                             kept=~stray if left_out else None)
    normalisation = Normalisation.fit(points)
    model_points = denoise.project_dense_cloud(normalisation.to_model(points), options, workers)
    return PreparedCloud(points=points, outliers=left_out, model_points=model_points,
                         normalisation=normalisation)
