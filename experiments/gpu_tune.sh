#!/usr/bin/env bash
# The tuner on one GPU (issue 23's GPU targets), each part under its own time limit, results under
# $OUT (default /tmp/gpu_tune).  Run from the repository root on the device machine:
#   bash experiments/gpu_tune.sh [smoke]          (PARTS="two_link_lm jaka_1khz" picks parts;
#   EXTRA="--set tune.normalize=joint" adds overrides to every part, words split on spaces)
# Installs the carried cp312 wheels (.whl/: cma, mujoco, mujoco-mjx, ...) --no-deps first, with
# `python -m pip` (the image's `pip` belongs to another interpreter).
#   two_link_cmaes  the packaged tune (configs/tune_two_link.toml, CMA-ES, 11,520 rollouts), end to end
#   two_link_lm     the same with tune.method = "lm" at 3,840 rollouts
#   jaka_1khz       the JAKA Zu 7 at 1 kHz (jaka_1khz.toml's loop and gains), 6 x 8 = 48 per-joint
#                   gains (the 7 shared fields of tune_jaka.toml and K), CMA-ES, each joint's error over
#                   its own start (tune.normalize = "joint": the wrist's error is 3-10x below the others')
set -u
OUT=${OUT:-/tmp/gpu_tune}; mkdir -p "$OUT"
for w in .whl/*.whl; do python -m pip install -q --no-deps "$w" > /dev/null 2>&1 || echo "pip could not install $w" | tee -a "$OUT/install.txt"; done
python -m pip install -q --no-deps -e . > /dev/null 2>&1 || echo "pip could not install diffctrl" | tee -a "$OUT/install.txt"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/gpu.txt" 2>&1
smoke=${1:-}
PARTS=${PARTS:-two_link_cmaes two_link_lm jaka_1khz}; MODE=${MODE:---fresh}; read -r -a X <<< "${EXTRA:-}"  # MODE=--resume continues $OUT/<part>
part() { name=$1; limit=$2; shift 2; case " $PARTS " in *" $name "*) ;; *) return;; esac; s=$(date +%s.%N)
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1; rc=$?
  echo "$name rc=$rc wall_s=$(python -c "print(round($(date +%s.%N) - $s, 1))")" | tee -a "$OUT/parts.txt"; }
if [ "$smoke" = smoke ]; then
  S=(--set run.horizon=0.6 --set run.steady_start=0.2 --set tune.run.horizon=0.4 --set tune.run.steady_start=0.2)
  B2=(--set tune.budget=64 --set tune.batch=4 --set tune.val_batch=2 --set tune.eval_batch=2 --set tune.cmaes.popsize=4)
  BJ=(--set tune.budget=32 --set tune.batch=2 --set tune.val_batch=2 --set tune.eval_batch=2 --set tune.cmaes.popsize=8)
else S=(); B2=(); BJ=(--set tune.budget=4096 --set tune.batch=8 --set tune.val_batch=8 --set tune.eval_batch=16 --set tune.cmaes.popsize=16); fi
part two_link_cmaes 240 python -m diffctrl.cli tune --config diffctrl/configs/tune_two_link.toml --out "$OUT/two_link_cmaes" "$MODE" "${S[@]}" "${B2[@]}" "${X[@]}"
part two_link_lm 240 python -m diffctrl.cli tune --config diffctrl/configs/tune_two_link.toml --out "$OUT/two_link_lm" "$MODE" --set 'tune.method="lm"' --set tune.budget=3840 "${S[@]}" "${B2[@]}" "${X[@]}"
J=(--set run.dt=0.001 --set run.substeps=1 --set run.sample_every=1 --set run.save_every=10
   --set observer.l1=10.0 --set observer.l2=15.0 --set observer.l3=15.0 --set observer.lipschitz=3.0
   --set observer.ndo_c1=40.0 --set observer.ndo_c2=400.0 --set 'observer.discretization="implicit"' --set observer.aligned=true
   --set controller.k1=50.0 --set 'controller.K=[174.0, 161.0, 25.8, 1.68, 0.437, 0.0465]'
   --set 'tune.fields=["observer.l1", "observer.l2", "observer.l3", "observer.lipschitz", "observer.ndo_c1", "observer.ndo_c2", "controller.k1", "controller.K"]'
   --set tune.per_joint=true --set 'tune.method="cmaes"' --set tune.normalize=joint)
part jaka_1khz 560 python -m diffctrl.cli tune --config diffctrl/configs/tune_jaka.toml --out "$OUT/jaka_1khz" "$MODE" "${J[@]}" "${S[@]}" "${BJ[@]}" "${X[@]}"
for d in $PARTS; do tail -4 "$OUT/$d.log"; done
