#!/usr/bin/env bash
# issue 29: four robots per world among 20 SFM pedestrians (the paper's crowd) and in circle_swap,
# the protocol (10 seeds x 48 episodes), the layers with predicted and with reciprocal robot rows
# (+ the deadlock turn), ORCA with the same robot slots, and the shipped learned teams
# (docs/multi_robot/policies/*_4robots_s*.pt), each also with its layer's deadlock turn. Tables: docs/multi_robot/eval/<scenario>_4robots/metrics.md
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
learned=()
for policy in docs/multi_robot/policies/*_4robots_s*.pt; do
  [ -e "$policy" ] && learned+=("$policy" "$policy[deadlock_turn=0.5]")
done
# circle_swap's circle has no room for 20 pedestrians beside 4 robots: 10 there
declare -A pedestrians=([paper]=20 [circle_swap]=10)
for scenario in ${SCENARIOS:-paper circle_swap}; do
  echo "=== $scenario $(date -u +%H:%M)"
  python scripts/evaluate.py goal_seeking orca cbf_qp "cbf_qp[robot_rows=reciprocal,deadlock_turn=0.5]" \
    cvar_bf_qp "cvar_bf_qp[robot_rows=reciprocal,deadlock_turn=0.5]" "${learned[@]}" \
    --scenario "$scenario" --num-pedestrians "${pedestrians[$scenario]}" \
    --num-robots 4 --num-obstacles 3 --num-robot-obstacles 1 --episodes 48 \
    --reward-set paper_code --seeds 10 --threads 1 --out-dir "docs/multi_robot/eval/${scenario}_4robots" \
    --overwrite || exit 1
done
echo "=== done $(date -u +%H:%M)"
