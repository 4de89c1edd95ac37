"""The passivity-based velocity filter (11) of the paper.

    dy/dt = -Lambda y + [p; xi],      y in R^7,  Lambda = diag(lambda_1..lambda_7) > 0

Its output ``y_dot = -Lambda y + [p; xi]`` stands in for the velocities the controller does
not measure (``y_dot ~ [v; xi_dot] / lambda`` at frequencies well below lambda). The input
is sampled every ``dt`` seconds and held (zero-order hold), so the exact discretisation is

    y[k+1] = exp(-Lambda dt) y[k] + (1 - exp(-Lambda dt)) Lambda^-1 u[k],

which is stable for every ``Lambda dt > 0`` (each pole exp(-lambda dt) lies in (0, 1)).
With b = (1 - exp(-Lambda dt)) Lambda^-1 (so b Lambda = 1 - exp(-Lambda dt)) the same update
reads y[k+1] = y[k] + b y_dot[k]: the output of the sample advances the state, which is how
``update`` computes it, on z = Lambda y (one output array per sample, the state updated in
place; ``y`` is z / Lambda).
"""
import math

import numpy as np

N_FILTER = 7  #: [p (3, m); xi (4, unit quaternion)]


def as_lambda(Lambda):
    """Lambda as a (7,) array of positive rates [1/s]: accepts one value (scalar or [x]) or 7.

    Raises ValueError on a wrong length, a non-finite or a non-positive entry.
    """
    lam = np.asarray(Lambda, dtype=float)
    if lam.ndim == 0 or lam.shape == (1,):
        lam = np.full(N_FILTER, float(lam.reshape(-1)[0]))
    if lam.shape != (N_FILTER,):
        raise ValueError(f'Lambda must be one value or {N_FILTER} values, got shape {lam.shape}')
    if not np.all(np.isfinite(lam)) or np.any(lam <= 0.0):
        raise ValueError(f'Lambda entries must be finite and > 0 [1/s], got {lam}')
    return lam


class VelocityFilter:
    """Filter (11) for one site, discretised exactly with a zero-order hold.

    Usage per servo sample k, with input u = [p; xi] (7,), p in metres, xi a unit quaternion
    made sign-continuous by the caller:

        y_dot = f.update(u)     # output at sample k: -Lambda y[k] + u[k]; then y -> y[k+1]

    The first call initialises ``y = Lambda^-1 u`` so the output starts at zero.
    """

    def __init__(self, Lambda, dt):
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f'filter sample time dt must be finite and > 0 [s], got {dt}')
        self.dt = float(dt)
        self._lam = as_lambda(Lambda)
        self._coefficients()
        self._z = None  # Lambda y (7,), the state as the update keeps it; None until a sample

    def _coefficients(self):
        self._c = -np.expm1(-self._lam * self.dt)      # b Lambda = 1 - exp(-Lambda dt)
        self._work = np.empty(N_FILTER)                # scratch of update (no allocation)

    @property
    def y(self):
        """Filter state y (7,) (a new array), None until the first sample."""
        return None if self._z is None else self._z / self._lam

    @property
    def Lambda(self):
        """Diagonal of Lambda (7,) [1/s]."""
        return self._lam.copy()

    def set_lambda(self, Lambda):
        """Change Lambda live without a jump in the output.

        The state is rescaled, y <- (Lambda_old / Lambda_new) y, so the pending output
        -Lambda y + u (for an unchanged input) is the same before and after the change:
        z = Lambda y, which the update keeps, is unchanged.
        """
        self._lam = as_lambda(Lambda)
        self._coefficients()

    def reset(self):
        """Forget the state; the next update re-initialises it with zero output."""
        self._z = None

    def update(self, u):
        """Output y_dot[k] = -Lambda y[k] + u[k] (7,), then advance the state to y[k+1].

        Raises ValueError (state unchanged) unless u is 7 finite values.
        """
        u = np.asarray(u, dtype=float)
        if u.shape != (N_FILTER,) or not math.isfinite(np.add.reduce(u)):
            if u.shape != (N_FILTER,) or not np.all(np.isfinite(u)):
                raise ValueError(f'filter input must be 7 finite values [p; xi], got {u!r}')
        return self.advance(u)

    def advance(self, u):
        """``update`` for an input the caller has already checked: u (7,) float, finite.

        The servo path (``SiteController.sense``) builds u from a pose it computed itself.
        On z = Lambda y: y_dot[k] = u[k] - z[k], z[k+1] = z[k] + (b Lambda) y_dot[k].
        """
        if self._z is None:
            self._z = np.array(u, dtype=float)         # y = Lambda^-1 u: zero output
        y_dot = u - self._z                            # -Lambda y[k] + u[k]
        np.multiply(self._c, y_dot, out=self._work)
        self._z += self._work                          # Lambda y[k+1] = Lambda (y[k] + b y_dot[k])
        return y_dot
