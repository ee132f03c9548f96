#!/bin/sh
# The budgeted tick's figure (issue 13): on scenes/cloth.toml at 60 Hz, with a constant drag,
# the achieved error estimate against runtime.step_budget, from the real server's stats.
# Writes docs/accuracy/budget.csv (one line per budget and method: the stats of 300 ticks,
# 5 s, after 2 s of warm-up). Needs the release binaries:
#   cargo build --release -p keel-server -p keel-client --bins
# and python3 for the medians. Run from the repository root: sh docs/accuracy/budget.sh
set -eu
T=${CARGO_TARGET_DIR:-target}/release
OUT=docs/accuracy/budget.csv
echo "method,step_budget,ticks,median_error_estimate,p99_error_estimate,budget_limited_share,median_substeps,median_substep_limit,median_substep_ms,overruns,missed_ticks" > "$OUT"
for method in implicit-euler ros34pw2; do
  for b in 0.1 0.2 0.4 0.6 0.8 1.0; do
    ns="budgetfig-$$-$method-${b#*.}"
    "$T/keel-server" run --namespace "$ns" --scene scenes/cloth.toml --rate 60 \
      --set "integrator.method=$method" --set "runtime.step_budget=$b" 2>/dev/null &
    pid=$!
    sleep 1
    "$T/keel" --namespace "$ns" drag --particle 1000 --force 0,2,0 --for 9s >/dev/null 2>&1 &
    dpid=$!
    sleep 2
    "$T/keel" --namespace "$ns" watch --stats --count 300 > "/tmp/$ns.jsonl"
    kill "$dpid" 2>/dev/null || true
    "$T/keel" --namespace "$ns" shutdown >/dev/null 2>&1 || kill "$pid"
    wait "$pid" || true
    python3 - "$method" "$b" "/tmp/$ns.jsonl" >> "$OUT" <<'EOF'
import json, sys, statistics as st
method, b, path = sys.argv[1], sys.argv[2], sys.argv[3]
rows = [json.loads(l) for l in open(path) if l.strip()]
rows = [r for r in rows if not r["paused"]]
e = sorted(r["error_estimate"] for r in rows)
p99 = e[min(len(e) - 1, int(0.99 * (len(e) - 1) + 0.5))]
lim = sum(r["budget_limited"] for r in rows) / len(rows)
print(f'{method},{b},{len(rows)},{st.median(e):.4g},{p99:.4g},{lim:.3f},'
      f'{st.median(r["substeps"] for r in rows):g},{st.median(r["substep_limit"] for r in rows):g},'
      f'{st.median(r["substep_ms"] for r in rows):.3f},'
      f'{rows[-1]["overruns"] - rows[0]["overruns"]},{rows[-1]["missed_ticks"] - rows[0]["missed_ticks"]}')
EOF
    rm -f "/tmp/$ns.jsonl"
  done
done
cat "$OUT"
