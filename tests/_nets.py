"""Random one- or more-hidden-layer nets of every variant, for the kernel and Hessian tests."""

from __future__ import annotations

import numpy as np

from nmpc.controller.fastpred import NetParams


def random_params(
    rng: np.random.Generator,
    hidden=(10,),
    increment=True,
    velocity=False,
    Ts=0.5,
    inputs="paper",
    linear=False,
) -> NetParams:
    no = 2 if velocity else 1
    ni = 12 if inputs == "all_voltages" else 9
    sizes = (ni, *hidden, no)
    ws = tuple(rng.normal(0, 0.5, (4, o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True))
    bs = tuple(rng.normal(0, 0.1, (4, o)) for o in sizes[1:])
    return NetParams(
        weights=ws,
        biases=bs,
        x_mean=rng.normal(0, 0.1, (4, ni)),
        x_std=rng.uniform(0.5, 10.0, (4, ni)),
        y_mean=rng.normal(0, 0.01, (4, no)),
        y_std=rng.uniform(0.01, 0.1, (4, no)),
        Ts=Ts,
        increment=increment,
        predict_velocity=velocity,
        layout=inputs,
        linear=rng.normal(0, 0.3, (4, no, ni)) if linear else None,
    )
