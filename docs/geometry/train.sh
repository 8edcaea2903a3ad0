#!/usr/bin/env bash
# issue 27 item 7: the proposed actor trained on the mix of the five scenes (map held out), both robot
# models (or those named: bash docs/geometry/train.sh unicycle)
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
models=("$@")
[ ${#models[@]} -gt 0 ] || models=(single_integrator unicycle)
for model in "${models[@]}"; do
  echo "=== train $model $(date -u +%H:%M)"
  python scripts/train.py --threads 1 --method cvar_bf --robot-model $model \
    --scenario "corridor,parallel_traffic,intersection,doorway,room" --num-pedestrians 10 \
    --pedestrians-react-to-robots true --num-obstacles 5 --num-segment-points 4 \
    --num-envs 510 --steps-per-env 32 --iterations 600 --seed 0 --run-dir runs/geometry/cvar_bf_$model || exit 1
  shipped=docs/geometry/policies/cvar_bf_${model}_mix.pt
  mkdir -p docs/geometry/policies
  if [ -e "$shipped" ]; then echo "kept $shipped (remove it to ship the new policy)"
  else cp runs/geometry/cvar_bf_$model/policy.pt "$shipped"; fi
done
echo "=== done $(date -u +%H:%M)"
