"""The first step of a reconstruction: a checked cloud in the model frame, ready to encode."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from surfr.core.features import Normalisation
from surfr.errors import InputError
from surfr.options import PrepareOptions
from surfr.prepare import denoise, outliers
from surfr.prepare.checks import MIN_POINTS, check_points

log = logging.getLogger("surfr.prepare")


@dataclass(frozen=True)
class PreparedCloud:
    """Model-frame float32 points [P, 3], the frame they were fitted in, and how many input
    points were left out as strays."""

    model_points: np.ndarray
    normalisation: Normalisation
    outliers: int


def prepare_cloud(points: object, options: PrepareOptions, workers: int = 1) -> PreparedCloud:
    """Check the cloud (InputError if bad), leave out stray points far from its main body, fit
    the model frame to the rest, and move a dense noisy cloud's points onto their local planes
    (``options``; ``workers``: threads of the neighbour searches)."""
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
    normalisation = Normalisation.fit(points)
    model_points = denoise.project_dense_cloud(normalisation.to_model(points), options, workers)
    return PreparedCloud(model_points, normalisation, left_out)
