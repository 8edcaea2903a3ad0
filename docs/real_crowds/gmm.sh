#!/usr/bin/env bash
# issue 28 item 3: the layers that predict with a GMM (CVaR-BF-QP, Adaptive-CVaR-BF, the proposed
# actor through policy.pt[gmm=world]) in the five ETH/UCY scenes with the motion GMM fitted on the
# four other scenes (docs/real_crowds/prediction.json, made by scripts/fit_real_crowds.py) instead
# of the paper's; the protocol of eval.sh, into eval/<scene>_<model>_fitted_gmm (table.py reads it).
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
models=("$@")
[ ${#models[@]} -gt 0 ] || models=(single_integrator unicycle)
declare -A most_present=([eth]=27 [hotel]=18 [univ]=75 [zara1]=20 [zara2]=20)
for model in "${models[@]}"; do
  policies=()
  for seed in 0 1 2; do policies+=("docs/reproduction/policies/cvar_bf_${model}_s${seed}.pt[gmm=world]"); done
  for scene in eth hotel univ zara1 zara2; do
    echo "=== $model $scene $(date -u +%H:%M)"
    # the GMM fitted with $scene left out, as evaluate.py's options
    read -r -a gmm < <(python - "$scene" <<'PY'
import json, sys
row = next(r for r in json.load(open("docs/real_crowds/prediction.json")) if r["scene"] == sys.argv[1])
print(" ".join(["--gmm-weights", *map(repr, row["gmm_weights"]), "--gmm-stds", *map(repr, row["gmm_stds"]),
                "--gmm-lateral-ratio", repr(row["gmm_lateral_ratio"])]))
PY
)
    python scripts/evaluate.py cvar_bf_qp adaptive_cvar_bf "${policies[@]}" "${gmm[@]}" \
      --scenario "eth_ucy[scene=$scene,robot=replace]" --pedestrian-policy replay \
      --num-pedestrians "${most_present[$scene]}" --robot-model "$model" --social \
      --seeds 10 --episodes 50 --threads 1 --out-dir "docs/real_crowds/eval/${scene}_${model}_fitted_gmm" \
      --overwrite || exit 1
  done
done
echo "=== done $(date -u +%H:%M)"
