#!/bin/sh
# Speed where registration works, on one GPU, in one go (under 9 minutes on an H100): drr
# bench's registration section (CT-like 512x512x133, step 1 voxel, detectors 128² to 512²:
# setup, peak memory, one view at a time, fixed cost per frame, batches of 16 and of 64) and
# nanodrr's fused Triton kernel on the same 200² rays (tests/peers/nanodrr_small.py), then
# one table. Not a test: a benchmark the lead runs on a lent card with a prebuilt binary.
#
#   tests/peers/speed_gpu.sh [path/to/drr] [out-dir]
#
# nanodrr needs torch with CUDA and Triton; nanodrr, roma and platformdirs importable (a
# folder tests/peers/py is put on the path first). Without them drr's rows still print.
set -u
DRR=${1:-target/release/drr}
OUT=${2:-${OUT:-/tmp/drr-speed}}
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$OUT"
[ -x "$DRR" ] || { echo "speed_gpu.sh: $DRR is not an executable drr" >&2; exit 2; }
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv,noheader 2>/dev/null

echo "== drr bench: registration sizes, batches of 16 =="
timeout 200 "$DRR" bench --only registration --devices gpu --detector 128,200,256,512 \
    --batch 16 --json "$OUT/drr16.json" || echo "drr bench (K=16) failed: $?"
echo "== drr bench: 200², batches of 64 =="
timeout 120 "$DRR" bench --only registration --devices gpu --detector 200 \
    --batch 64 --json "$OUT/drr64.json" || echo "drr bench (K=64) failed: $?"
echo "== nanodrr (fused Triton kernel), 200² =="
timeout 180 python3 "$HERE/nanodrr_small.py" 512x512x133 200 "$OUT/nanodrr.json" \
    || echo "nanodrr failed: $?"

echo "== summary (views/s; ratio: drr over nanodrr, same card, same 200² rays) =="
python3 - "$OUT" <<'EOF'
import json, os, sys
out = sys.argv[1]
def load(name):
    try:
        with open(os.path.join(out, name)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
rows = []
for name in ("drr16.json", "drr64.json"):
    r = load(name)
    rows += (r or {}).get("registration", [])
print(f"{'detector':<9} {'K':>3} {'setup s':>7} {'peak MiB':>8} {'1-view fps':>10} {'fixed us':>9} "
      f"{'2 in flight':>11} {'batch v/s':>10} {'fixed us/v':>10}")
for r in rows:
    d = r["detector"]
    print(f"{d[0]}x{d[1]:<5} {r['batch']:>3} {r['setup_s']:>7.2f} {(r['peak_rss_bytes'] or 0) >> 20:>8} "
          f"{r['single_fps']:>10.0f} {r['fixed_us']['median']:>9.1f} {r['in_flight_fps']:>11.0f} "
          f"{r['batch_views_per_s']:>10.0f} {r['batch_fixed_us_per_view']['median']:>10.1f}")
nano = load("nanodrr.json")
if nano:
    by_k = {r["K"]: r for r in nano["rows"]}
    at200 = {r["batch"]: r for r in rows if r["detector"] == [200, 200]}
    print(f"\nnanodrr on {nano['device']}, {nano['volume']}, {nano['detector']}²:")
    for k, r in sorted(by_k.items()):
        print(f"  K={k:<4} {r['views_per_s_wall']:>9.0f} views/s wall, {r['views_per_s_events']:>9.0f} (events)")
    one = next(iter(at200.values()), None)
    if one and 1 in by_k:
        print(f"one view at a time: drr {one['single_fps']:.0f} fps vs nanodrr {by_k[1]['views_per_s_wall']:.0f}"
              f" -> {one['single_fps'] / by_k[1]['views_per_s_wall']:.2f}x")
    for k, r in sorted(at200.items()):
        if k in by_k:
            print(f"batches of {k}: drr {r['batch_views_per_s']:.0f} views/s vs nanodrr "
                  f"{by_k[k]['views_per_s_wall']:.0f} -> {r['batch_views_per_s'] / by_k[k]['views_per_s_wall']:.2f}x")
EOF
