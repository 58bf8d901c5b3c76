#!/usr/bin/env bash
# Alternating A/B of a batch through the API (bench/latency.py): a baseline checkout vs this one, round by round,
# so both see the same machine load; prints the pooled median seconds per batch of each side, their ratio and the
# per-stage medians, and writes OUTDIR/summary.json. Each checkout needs its own .venv (bash scripts/dev test ...).
# Usage: BASE_DIR=/path/to/baseline-checkout bash bench/latency_ab.sh ROUNDS OUTDIR [extra latency.py args]
# e.g.   git worktree add ../base 245d2fb && BASE_DIR=../base bash bench/latency_ab.sh 3 out/lat_ab \
#          --scenes kitti00,kitti02-street --limit 8
set -u
here=$(pwd)
rounds=$1; out=$(realpath -m "$2"); shift 2
mkdir -p "$out"
for i in $(seq 1 "$rounds"); do
  for side in base main; do
    dir=${BASE_DIR:?set BASE_DIR to the baseline checkout}; [ "$side" = main ] && dir=$here
    echo "== round $i $side $(date -u +%H:%M:%S) load $(cut -d' ' -f1-3 /proc/loadavg)"
    (cd "$dir" && .venv/bin/python bench/latency.py --out "$out/${side}_$i.json" "$@" 2>&1 | tail -4)
  done
done
python3 - "$out" <<'PY'
import json, sys, glob, statistics as st
out = sys.argv[1]
secs, meds, stages = {}, {}, {}
for side in ("base", "main"):
    for f in sorted(glob.glob(f"{out}/{side}_*.json")):
        r = json.load(open(f))
        for k, v in r["api"]["configs"].items():
            meds.setdefault(side, []).append(v["seconds_per_batch"]["median"])
            for rec in v["records"]:
                secs.setdefault(side, []).append(rec["seconds"])
                for sk, sv in (rec.get("timings") or {}).items():
                    if isinstance(sv, (int, float)):
                        stages.setdefault(side, {}).setdefault(sk, []).append(sv)
            rec_sc = {s: p.get("recall_25cm_2deg") for s, p in v["per_scene"].items()}
            print(f, "median", v["seconds_per_batch"]["median"], "recall", rec_sc)
res = {}
for side in secs:
    res[side] = {"runs_median_s": meds[side], "pooled_median_s": st.median(secs[side]), "n": len(secs[side]),
                 "stage_medians": {k: round(st.median(v), 4) for k, v in stages[side].items()}}
    print(side, "pooled median", round(st.median(secs[side]), 3), "n", len(secs[side]), "run medians", meds[side])
if "base" in secs and "main" in secs:
    res["ratio_pooled_median"] = round(st.median(secs["main"]) / st.median(secs["base"]), 3)
    print("ratio main/base (pooled medians)", res["ratio_pooled_median"])
    for k in sorted(set(res["base"]["stage_medians"]) | set(res["main"]["stage_medians"])):
        print(f"  {k:24s} {res['base']['stage_medians'].get(k)} -> {res['main']['stage_medians'].get(k)}")
json.dump(res, open(f"{out}/summary.json", "w"), indent=1)
PY
