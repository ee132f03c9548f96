#!/bin/sh
# Issue 13's 60 s check of the budgeted tick, on the real server at 60 Hz with a drag: for
# scenes/cloth.toml and scenes/cloth-100.toml, runtime.step_budget = 0.8 and rtol = atol =
# 1e-2 (METHOD, BUDGET, TOL override them), 3600 ticks of stats after 1 s of warm-up. Prints per
# scene: the overruns and missed periods over the 60 s, the share of ticks whose estimate is
# at or under the tolerance (error_estimate <= 1, the weighted norm), the share of
# budget-limited ticks, and the substeps and per-substep cost. Needs the release binaries:
#   cargo build --release -p keel-server -p keel-client --bins
# Run from the repository root: sh docs/accuracy/budget60.sh
set -eu
T=${CARGO_TARGET_DIR:-target}/release
METHOD=${METHOD:-implicit-euler}
BUDGET=${BUDGET:-0.8}
# A tolerance the budget allows on cloth.toml here (the scenes' default, rtol 1e-3 and
# atol 1e-6, needs more substeps than fit: every tick budget-limited).
TOL=${TOL:-1e-2}
for scene in ${SCENES:-cloth.toml cloth-100.toml}; do
  ns="budget60-$$-${scene%.toml}"
  "$T/keel-server" run --namespace "$ns" --scene "scenes/$scene" --rate 60 \
    --set "integrator.method=$METHOD" --set "runtime.step_budget=$BUDGET" \
    --set "integrator.rtol=$TOL" --set "integrator.atol=$TOL" 2>/dev/null &
  pid=$!
  sleep 1
  # A constant 2 N force on particle 1 (the first row), held until the stats are read: a
  # server that cannot keep 60 Hz takes longer than 60 s for its 3600 ticks.
  "$T/keel" --namespace "$ns" drag --particle 1 --force 0,0,2 --for 150s >/dev/null 2>&1 &
  dpid=$!
  sleep 1
  "$T/keel" --namespace "$ns" watch --stats --count 3600 > "/tmp/$ns.jsonl"
  kill "$dpid" 2>/dev/null || true
  "$T/keel" --namespace "$ns" shutdown >/dev/null 2>&1 || kill "$pid"
  wait "$pid" || true
  python3 - "$scene" "$METHOD" "$BUDGET" "$TOL" "/tmp/$ns.jsonl" <<'EOF'
import json, sys, statistics as st
scene, method, b, tol, path = sys.argv[1:6]
rows = [json.loads(l) for l in open(path) if l.strip()]
n = len(rows)
ok = sum(r["error_estimate"] <= 1.0 for r in rows) / n
lim = sum(r["budget_limited"] for r in rows) / n
drags = min(r["active_drags"] for r in rows)
print(f'{scene} {method} step_budget {b} tol {tol}: {n} ticks ({rows[0]["tick"]}..{rows[-1]["tick"]}), '
      f'drag held on every tick: {drags >= 1}; overruns {rows[-1]["overruns"] - rows[0]["overruns"]}, '
      f'missed periods {rows[-1]["missed_ticks"] - rows[0]["missed_ticks"]}; '
      f'estimate <= 1 on {100 * ok:.2f}% of ticks (median {st.median(r["error_estimate"] for r in rows):.3g}, '
      f'max {max(r["error_estimate"] for r in rows):.3g}); budget-limited {100 * lim:.2f}%; '
      f'substeps median {st.median(r["substeps"] for r in rows):g} max {max(r["substeps"] for r in rows)}, '
      f'limit median {st.median(r["substep_limit"] for r in rows):g}; '
      f'substep {st.median(r["substep_ms"] for r in rows):.2f} ms median; '
      f'tick work {st.median(r["step_ms"] for r in rows):.2f} ms median, {max(r["step_ms"] for r in rows):.2f} max')
EOF
  rm -f "/tmp/$ns.jsonl"
done
