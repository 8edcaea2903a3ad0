#!/usr/bin/env bash
# issue 27 item 7: the optimisation baselines and the proposed actor trained on the mix
# (docs/geometry/policies, made by docs/geometry/train.sh) in each scenario with walls, both robot
# models (or those named: bash docs/geometry/eval.sh unicycle), the protocol (10 x 50).
# PART=baselines or PART=learned runs one part (baselines into eval/<scene>_<model>, the policy into
# eval/<scene>_<model>_learned, which table.py reads as well); the default runs both.
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
part=${PART:-all}
case "$part" in all|baselines|learned) ;; *) echo "PART must be all, baselines or learned, got $part" >&2; exit 2;; esac
models=("$@")
[ ${#models[@]} -gt 0 ] || models=(single_integrator unicycle)
for model in "${models[@]}"; do
  learned=docs/geometry/policies/cvar_bf_${model}_mix.pt
  if [ "$part" = learned ] && [ ! -f "$learned" ]; then echo "no $learned: run docs/geometry/train.sh $model" >&2; exit 2; fi
  [ -f "$learned" ] || learned=
  for scenario in corridor parallel_traffic intersection doorway room "map[file=docs/maps/office.yaml]"; do
    name=$(echo "$scenario" | sed 's/\[.*//')
    case "$part" in
      all) controllers=(goal_seeking cbf_qp cvar_bf_qp adaptive_cvar_bf orca $learned); out="${name}_${model}";;
      baselines) controllers=(goal_seeking cbf_qp cvar_bf_qp adaptive_cvar_bf orca); out="${name}_${model}";;
      learned) controllers=("$learned"); out="${name}_${model}_learned";;
    esac
    python scripts/evaluate.py "${controllers[@]}" \
      --scenario "$scenario" --robot-model "$model" --num-pedestrians 10 --pedestrians-react-to-robots true \
      --num-obstacles 5 --num-segment-points 4 --seeds 10 --episodes 50 --threads 1 \
      --out-dir "docs/geometry/eval/$out" --overwrite || exit 1
  done
done
echo "=== done $(date -u +%H:%M)"
