#!/usr/bin/env bash
# issue 28 item 5: every optimisation baseline and every shipped policy (docs/reproduction/policies,
# trained on the synthetic ring crowd) in the five ETH/UCY scenes, replayed with SocNavBench's protocol
# (the robot takes a recorded pedestrian's place), both robot models (or those named:
# bash docs/real_crowds/eval.sh unicycle), the protocol (10 x 50) with the social metrics.
# Replayed pedestrians do not react to the robot. Variants, each into eval/<scene>_<model><suffix>:
#   SCENES="paper" (or any list of the five and paper): the same controllers in the paper's
#     synthetic world, the in-distribution reference;
#   CENTRE=1 (suffix _centred): the scenes shifted to the origin (eth_ucy[centre=True]), the shipped
#     policies only: the optimisation baselines read relative positions, so a shift changes nothing
#     for them, while the policies' world-frame observations see the data's coordinates;
#   FITTED_GMM=1 (suffix _fitted_gmm, issue 28 item 3): the layers that predict with a GMM
#     (CVaR-BF-QP, Adaptive-CVaR-BF, the proposed actor through policy.pt[gmm=world]) with the motion
#     GMM fitted on the four other scenes (docs/real_crowds/prediction.json, scripts/fit_real_crowds.py).
# Tables: python docs/real_crowds/table.py
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
models=("$@")
[ ${#models[@]} -gt 0 ] || models=(single_integrator unicycle)
declare -A most_present=([eth]=27 [hotel]=18 [univ]=75 [zara1]=20 [zara2]=20)
for model in "${models[@]}"; do
  policies=()
  for method in ppo crowdnav_cv crowdnav_inferred barriernet cvar_bf; do
    for seed in 0 1 2; do policies+=("docs/reproduction/policies/${method}_${model}_s${seed}.pt"); done
  done
  for scene in ${SCENES:-eth hotel univ zara1 zara2}; do
    echo "=== $model $scene $(date -u +%H:%M)"
    controllers=(goal_seeking cbf_qp cvar_bf_qp adaptive_cvar_bf orca "${policies[@]}")
    options="robot=replace" suffix="" gmm=()
    if [ -n "$CENTRE" ]; then controllers=("${policies[@]}"); options="robot=replace,centre=True" suffix=_centred; fi
    if [ -n "$FITTED_GMM" ]; then
      controllers=(cvar_bf_qp adaptive_cvar_bf)
      for seed in 0 1 2; do controllers+=("docs/reproduction/policies/cvar_bf_${model}_s${seed}.pt[gmm=world]"); done
      suffix=_fitted_gmm
      # the GMM fitted with $scene left out, as evaluate.py's options
      read -r -a gmm < <(python - "$scene" <<'PY'
import json, sys
row = next(r for r in json.load(open("docs/real_crowds/prediction.json")) if r["scene"] == sys.argv[1])
print(" ".join(["--gmm-weights", *map(repr, row["gmm_weights"]), "--gmm-stds", *map(repr, row["gmm_stds"]),
                "--gmm-lateral-ratio", repr(row["gmm_lateral_ratio"])]))
PY
)
    fi
    if [ "$scene" = paper ]; then world=(--scenario paper)
    else world=(--scenario "eth_ucy[scene=$scene,$options]" --pedestrian-policy replay \
                --num-pedestrians "${most_present[$scene]}"); fi
    python scripts/evaluate.py "${controllers[@]}" "${world[@]}" "${gmm[@]}" --robot-model "$model" --social \
      --seeds 10 --episodes 50 --threads 1 --out-dir "docs/real_crowds/eval/${scene}_${model}${suffix}" \
      --overwrite || exit 1
  done
done
echo "=== done $(date -u +%H:%M)"
