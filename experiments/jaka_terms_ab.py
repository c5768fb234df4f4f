"""A/B of the JAKA nominal model's ``terms`` (issue 17): the pre-issue model, the current one,
and the variant not kept (G in its own pass, apart from the batched velocity passes), as the
controller (v ≠ q̇) and the observer (v = q̇) call them.  Accuracy against the old model, then
time per call, all cases interleaved, best of 7.

    python experiments/jaka_terms_ab.py [BATCH]
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import diffctrl  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import profile_jaka as pj  # noqa: E402
from diffctrl.plants import mjx_arm  # noqa: E402

m, d0 = mjx_arm.put(mjx_arm.load_mj_model(), jnp.float32)
new, old, g_apart = mjx_arm.make_model(m, d0), pj.legacy_model(m, d0), pj.g_apart_terms(m, d0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("batch", nargs="?", type=int, default=256, help="rollouts per call (default 256)")
    B = ap.parse_args().batch
    rng = np.random.default_rng(0)
    q, qd, v = (jnp.asarray(rng.uniform(-1, 1, (B, 6)), jnp.float32) for _ in range(3))
    P = pj.bcast(mjx_arm.scaled_inertia(22.0, jnp.float32), B)
    cases = [("old, controller's call", lambda p, d: old.terms(p, *d), (q, qd, v)),
             ("current, controller's call", lambda p, d: new.terms(p, *d), (q, qd, v)),
             ("G apart, controller's call", lambda p, d: g_apart(p, *d), (q, qd, v)),
             ("old, observer's call (v = qd)", lambda p, d: old.terms(p, d[0], d[1], d[1]), (q, qd)),
             ("current, observer's call", lambda p, d: new.terms(p, d[0], d[1], d[1]), (q, qd)),
             ("G apart, observer's call", lambda p, d: g_apart(p, d[0], d[1], d[1]), (q, qd))]
    for name, f, d in cases:
        ref = cases[0][1] if len(d) == 3 else cases[3][1]
        out, r = jax.jit(jax.vmap(f))(P, d), jax.jit(jax.vmap(ref))(P, d)
        err = max(float(jnp.max(jnp.abs(a - b)) / float(jnp.max(jnp.abs(b)))) for a, b in zip(out, r))
        print(f"{name:32s} max relative difference from the old model {err:.2g}", flush=True)
    timers = [pj.compile_stage(f, P, d)[0] for _, f, d in cases]
    print(f"\nbatch {B}, {jax.default_backend()}")
    for (name, _, _), s in zip(cases, pj.time_round_robin(timers, 40, 7)):
        print(f"{name:32s} {s * 1e6:9.1f} us/call {s / B * 1e9:9.1f} ns/env", flush=True)


if __name__ == "__main__":
    main()
