#!/usr/bin/env bash
# issue 29: four robots per world among 20 SFM pedestrians (the paper's crowd) and in circle_swap,
# the protocol (10 seeds x 48 episodes), the layers with predicted and with reciprocal robot rows
# (+ the deadlock turn), ORCA with the same robot slots, and the shipped learned teams
# (docs/multi_robot/policies/*_4robots_s*.pt), each also with its layer's deadlock turn. Tables:
# docs/multi_robot/eval/<scenario>_4robots/metrics.md; the teams that observe their teammates' intent
# (cvar_bf_intent_*, robot_intent) in docs/multi_robot/eval/<scenario>_4robots_intent/.
# PART=intent evaluates only those; PART=eight the layers and every shipped team (trained with 4 or
# 8 robots) with eight robots per world in the paper's crowd, into docs/multi_robot/eval/paper_8robots/.
cd "$(dirname "$0")/../.."
export MARL_CROWD_THREADS=1
learned=()
intent=()
for policy in docs/multi_robot/policies/*_4robots_s*.pt; do
  [ -e "$policy" ] || continue
  case "$policy" in
    *_intent_*) intent+=("$policy" "$policy[deadlock_turn=0.5]") ;;
    *) learned+=("$policy" "$policy[deadlock_turn=0.5]") ;;
  esac
done
# circle_swap's circle has no room for 20 pedestrians beside 4 robots: 10 there
declare -A pedestrians=([paper]=20 [circle_swap]=10)
protocol() {  # out-dir, controllers...
  local out=$1
  shift
  python scripts/evaluate.py "$@" \
    --scenario "$scenario" --num-pedestrians "${pedestrians[$scenario]}" \
    --num-robots "${robots:-4}" --num-obstacles 3 --num-robot-obstacles 1 --episodes 48 \
    --reward-set paper_code --seeds 10 --threads 1 --out-dir "$out" --overwrite
}
if [ "${PART:-all}" = eight ]; then
  scenario=paper robots=8
  teams=()
  for policy in docs/multi_robot/policies/*robots_s*.pt; do
    [ -e "$policy" ] && teams+=("$policy")
  done
  protocol docs/multi_robot/eval/paper_8robots orca cbf_qp cvar_bf_qp "${teams[@]}" || exit 1
  echo "=== done $(date -u +%H:%M)"
  exit 0
fi
for scenario in ${SCENARIOS:-paper circle_swap}; do
  echo "=== $scenario $(date -u +%H:%M)"
  if [ "${PART:-all}" != intent ]; then
    protocol "docs/multi_robot/eval/${scenario}_4robots" goal_seeking orca cbf_qp \
      "cbf_qp[robot_rows=reciprocal,deadlock_turn=0.5]" cvar_bf_qp "cvar_bf_qp[robot_rows=reciprocal,deadlock_turn=0.5]" \
      "${learned[@]}" || exit 1
  fi
  if [ ${#intent[@]} -gt 0 ]; then
    protocol "docs/multi_robot/eval/${scenario}_4robots_intent" "${intent[@]}" || exit 1
  fi
done
echo "=== done $(date -u +%H:%M)"
