"""Check a gradient against central differences, on your own function.

:func:`check_grad` evaluates the automatic derivative of a scalar function (``jax.grad`` or
forward mode) and the central difference of the same function, entry by entry, and reports
both with their relative error.  It is the closed-loop counterpart of
``jax.test_util.check_grads``: it works on any pytree of float arrays (a gain vector, a dict
``{"controller.k1": ..., "observer.l1": ...}`` for :func:`diffctrl.param_builder`), evaluates
the 2·n perturbed functions as one vmapped batch, and returns a report you can print.

A closed-loop rollout is only as differentiable as its discretisation: the default config's
implicit observer (``observer.discretization = "implicit"``) gives float32 gradients that match
central differences (the README's example); the explicit (sign-driven) form gives NaN or
round-off float32 gradients.  When a check fails, rerun it in float64
(``jax.config.update("jax_enable_x64", True)`` and ``run.dtype = "float64"``) to tell round-off
from a kink of the loss (saturation at the start-up).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree


class GradCheckError(AssertionError):
    """Raised by :func:`check_grad` when AD and central differences disagree; ``.report`` holds
    the :class:`GradReport`."""

    def __init__(self, report: "GradReport"):
        super().__init__(f"gradient check failed:\n{report}")
        self.report = report


class GradReport(NamedTuple):
    """The result of :func:`check_grad`, one entry per checked derivative.

    Attributes
    ----------
    names : list of str
        ``"x[0]"``-style names of the entries (pytree path and index); second-order entries
        are ``"x[0], x[1]"`` (∂²f / ∂x0 ∂x1).
    order : numpy.ndarray of int
        1 for gradient entries, 2 for Hessian entries.
    ad, fd : numpy.ndarray of float
        The automatic derivative and the central difference, in units of f per unit of x.
    rel_err : numpy.ndarray of float
        |ad − fd| / max(|ad|, |fd|) (0 where both are 0; inf where either is not finite).
    ok : numpy.ndarray of bool
        |ad − fd| <= atol + rtol · max(|ad|, |fd|), both finite.
    step : numpy.ndarray of float
        The difference step h of each entry (in units of x).
    value : float
        f(x).
    dtype : str
        The dtype of x (``"float32"``): an AD entry whose square overflows it
        (:attr:`overflow`) gets a hint when the report is printed.
    """

    names: list
    order: np.ndarray
    ad: np.ndarray
    fd: np.ndarray
    rel_err: np.ndarray
    ok: np.ndarray
    step: np.ndarray
    value: float
    dtype: str = "float64"

    @property
    def passed(self) -> bool:
        """True when every entry agrees."""
        return bool(np.all(self.ok))

    @property
    def overflow(self) -> np.ndarray:
        """Per entry: |AD| >= sqrt(finfo(dtype).max), so AD² is inf in the dtype (float32:
        |AD| >= 1.8e19): Adam's / RMSProp's update from such a gradient is exactly 0 and a
        naive global norm is inf, even when AD and central differences agree."""
        lim = float(np.sqrt(np.finfo(np.dtype(self.dtype)).max))
        return np.abs(self.ad) >= lim

    def hint(self) -> str | None:
        """A note on what the report shows beyond agreement (a gradient that overflows), or None."""
        over = self.overflow
        if not np.any(over):
            return None
        big = float(np.max(np.abs(self.ad[over])))
        return (f"note: |AD| up to {big:.2g}: its square overflows {self.dtype}, so Adam / RMSProp take a zero step "
                f"and optax.clip_by_global_norm scales it to 0; the loss is ill-conditioned on this loop (saturation, "
                f"a stiff start-up: README, Gradients). Clip with diffctrl.optim.clip_by_global_norm, tune in log "
                f"space, or shorten the horizon / move the window past the start-up.")

    def __str__(self) -> str:
        width = max([len(n) for n in self.names] + [5])
        lines = [f"f(x) = {self.value:.6g}",
                 f"{'entry':<{width}}  {'AD':>13}  {'central diff':>13}  {'rel err':>9}  {'h':>8}"]
        for i, name in enumerate(self.names):
            flag = "" if self.ok[i] else "  MISMATCH"
            lines.append(f"{name:<{width}}  {self.ad[i]:>13.6e}  {self.fd[i]:>13.6e}  "
                         f"{self.rel_err[i]:>9.2e}  {self.step[i]:>8.1e}{flag}")
        if (note := self.hint()) is not None:
            lines.append(note)
        return "\n".join(lines)


def _names(x) -> list[str]:
    leaves = jax.tree_util.tree_flatten_with_path(x)[0]
    out = []
    for path, leaf in leaves:
        base = jax.tree_util.keystr(path) or "x"
        base = base[2:-2] if base.startswith("['") and base.endswith("']") and base.count("'") == 2 else base
        size = int(np.size(leaf))
        out += [base] if np.ndim(leaf) == 0 else [f"{base}[{', '.join(map(str, np.unravel_index(i, np.shape(leaf))))}]"
                                                   for i in range(size)]
    return out


def _compare(ad, fd, rtol, atol):
    ad, fd = np.asarray(ad, np.float64), np.asarray(fd, np.float64)
    scale = np.maximum(np.abs(ad), np.abs(fd))
    err = np.abs(ad - fd)
    finite = np.isfinite(ad) & np.isfinite(fd)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.where(finite, np.where(scale > 0, err / np.where(scale > 0, scale, 1.0), 0.0), np.inf)
    ok = finite & (err <= atol + rtol * scale)
    return ad, fd, rel, ok


def check_grad(f: Callable[[Any], jax.Array], x, *, eps: float | None = None, rtol: float | None = None,
               atol: float = 0.0, order: int = 1, mode: str = "rev", raise_on_mismatch: bool = True,
               vmap: bool = True) -> GradReport:
    """Compare the automatic derivative of ``f`` at ``x`` with central differences.

    Parameters
    ----------
    f : callable
        A scalar function of ``x`` built from jax operations (e.g. a rollout's metric).  It is
        jitted here; it must not close over tracers.
    x : array or pytree of float arrays
        The point (a float, an array, or a dict / NamedTuple of them, e.g. the values of a
        :func:`diffctrl.param_builder` dict).  Integer leaves are rejected.
    eps : float, optional
        Relative difference step: entry i moves by h_i = eps · max(|x_i|, 1) (in units of x_i).
        Default: the cube root of the dtype's machine epsilon (6e-6 in float64, 5e-3 in
        float32), the step that balances truncation and round-off for central differences.
    rtol, atol : float, optional
        An entry agrees when |AD − FD| <= atol + rtol · max(|AD|, |FD|).  Default rtol: 1e-4 in
        float64, 1e-2 in float32.  Closed loops over long horizons usually need 1e-3–1e-2.
    order : {1, 2}
        1: the gradient (n entries).  2: also the Hessian (forward-over-reverse AD against
        central differences of ``jax.grad``, n² more entries).
    mode : {"rev", "fwd"}
        First-order AD by reverse mode (``jax.grad``) or forward mode (``jax.jacfwd``, one JVP
        per entry).
    raise_on_mismatch : bool
        Raise :class:`GradCheckError` (with the report) when an entry disagrees; else only
        flag it in the report (``report.ok``, ``report.passed``).
    vmap : bool
        Evaluate the 2·n perturbed points as one vmapped batch (False: one call each, for
        functions that cannot be batched or do not fit in memory 2·n times).

    Returns
    -------
    GradReport
        AD value, central difference, relative error and verdict per entry; ``print`` it.

    Raises
    ------
    GradCheckError
        On a mismatch or a non-finite derivative, when ``raise_on_mismatch``.
    ValueError
        When ``f`` does not return a scalar, ``x`` has non-float leaves, or an argument is out
        of range.
    """
    if order not in (1, 2):
        raise ValueError(f"check_grad: order must be 1 or 2, got {order!r}")
    if mode not in ("rev", "fwd"):
        raise ValueError(f"check_grad: mode must be 'rev' or 'fwd', got {mode!r}")
    x = jax.tree.map(lambda v: jnp.asarray(v, float) if isinstance(v, (int, float)) else jnp.asarray(v), x)
    for leaf in jax.tree.leaves(x):
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise ValueError(f"check_grad: x must have float leaves, got dtype {leaf.dtype}")
    flat, unravel = ravel_pytree(x)
    n = flat.shape[0]
    dtype = flat.dtype
    eps = float(np.finfo(dtype).eps ** (1.0 / 3.0)) if eps is None else float(eps)
    if not eps > 0:
        raise ValueError(f"check_grad: eps must be > 0, got {eps}")
    rtol = (1e-4 if dtype == jnp.float64 else 1e-2) if rtol is None else float(rtol)

    def g(v):
        out = f(unravel(v))
        if jnp.ndim(out) != 0:
            raise ValueError(f"check_grad: f must return a scalar, got shape {jnp.shape(out)}")
        return out

    h = eps * np.maximum(np.abs(np.asarray(flat, np.float64)), 1.0)
    h_arr = jnp.asarray(h, dtype)
    # exactly representable steps: (x + h) - (x - h) as stored, not 2h
    plus = flat[None, :] + jnp.diag(h_arr)
    minus = flat[None, :] - jnp.diag(h_arr)
    span = jnp.diagonal(plus - minus).astype(jnp.float64 if jax.config.jax_enable_x64 else dtype)

    def batched(fn, pts):
        if vmap:
            return jax.jit(jax.vmap(fn))(pts)
        fj = jax.jit(fn)
        return jnp.stack([fj(p) for p in pts])

    value = float(jax.jit(g)(flat))
    ad1 = jax.jit(jax.grad(g) if mode == "rev" else jax.jacfwd(g))(flat)
    fvals = batched(g, jnp.concatenate([plus, minus]))
    fd1 = (fvals[:n] - fvals[n:]) / span
    names, orders = _names(x), [1] * n
    ad_all, fd_all, steps = [np.asarray(ad1)], [np.asarray(fd1)], [np.asarray(span) / 2]
    if order == 2:
        hess = jax.jit(jax.jacfwd(jax.grad(g)))(flat)  # (n, n): H[i, j] = ∂²f / ∂x_i ∂x_j
        gvals = batched(jax.grad(g), jnp.concatenate([plus, minus]))  # row k: ∇f(x ± h_k e_k)
        fd2 = ((gvals[:n] - gvals[n:]) / span[:, None]).T  # fd2[i, k] ≈ ∂(∂f/∂x_i) / ∂x_k, as hess
        base = _names(x)
        names += [f"{base[i]}, {base[j]}" for i in range(n) for j in range(n)]
        orders += [2] * (n * n)
        ad_all.append(np.asarray(hess).reshape(-1))
        fd_all.append(np.asarray(fd2).reshape(-1))
        steps.append(np.tile(np.asarray(span) / 2, n))
    ad, fd, rel, ok = _compare(np.concatenate(ad_all), np.concatenate(fd_all), rtol, atol)
    report = GradReport(names=names, order=np.asarray(orders), ad=ad, fd=fd, rel_err=rel, ok=ok,
                        step=np.concatenate(steps).astype(np.float64), value=value, dtype=str(np.dtype(dtype)))
    if raise_on_mismatch and not report.passed:
        raise GradCheckError(report)
    return report
