#!/usr/bin/env bash
# issue 27 item 7: the optimisation baselines in each scenario with walls, both robot models, the protocol (10 x 50)
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
for model in single_integrator unicycle; do
  for scenario in corridor parallel_traffic intersection doorway room "map[file=docs/maps/office.yaml]"; do
    name=$(echo "$scenario" | sed 's/\[.*//')
    python scripts/evaluate.py goal_seeking cbf_qp cvar_bf_qp adaptive_cvar_bf orca \
      --scenario "$scenario" --robot-model "$model" --num-pedestrians 10 --pedestrians-react-to-robots true \
      --num-obstacles 5 --num-segment-points 4 --seeds 10 --episodes 50 --threads 1 \
      --out-dir "docs/geometry/eval/${name}_${model}" || exit 1
  done
done
echo "=== done $(date -u +%H:%M)"
