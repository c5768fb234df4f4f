#!/usr/bin/env bash
# Baseline gains on the tuned comparison's loop (implicit observer, dt = 2e-3): the compare config's
# gains (chosen at dt = 1e-4) and a decade lower along the gain the coarse step limits.  Prints the
# plain compare table (nominal case); docs/compare.md ("Starting gains").  Run from the repo root.
args=(--out "${OUT:-/tmp/compare_tuned_probe}" --fresh --set 'observer.discretization="implicit"' --set run.dt=2e-3 --set 'observer.ndo_discretization="exact"' --set run.save_every=5)
m(){ name=$1; kind=$2; shift 2; args+=(--set "compare.$name.label=\"$name\"" --set "compare.$name.observer.use_ndo=false" --set "compare.$name.controller.kind=\"$kind\""); for kv in "$@"; do args+=(--set "compare.$name.controller.$kv"); done; }
for g in 30 100 300; do m nn$g nn_adaptive gamma=$g.0 lam=10.0 K_v=10.0; done
for g in 100 1000 10000; do m fz$g fuzzy_adaptive gamma=$g.0 lam=10.0 K_D=10.0; done
for k in 400 1600; do m pd$k pd_gravity Kp=$k.0 Kd=20.0; done
for k in 900 2500; do m ct$k computed_torque Kp=$k.0 Kd=60.0; done
for p in 1 2; do m rb$p robust_adaptive phi=$p.0 lam=20.0 gamma=100.0 k_s=15.0; done
python -m diffctrl.cli compare "${args[@]}" "$@"
