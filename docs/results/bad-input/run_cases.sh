#!/usr/bin/env bash
# The seven failure cases of the reliability review, as a user would run them, on copies of a
# fresh synthetic world in a scratch folder: bash docs/results/bad-input/run_cases.sh > log.txt
set -u
REPO=$(cd "$(dirname "$0")/../../.." && pwd)
D=$REPO/.venv/bin/dogmflow
PY=$REPO/.venv/bin/python
WORK=$(mktemp -d)
cd "$WORK"
echo "commit $(git -C "$REPO" rev-parse --short HEAD), scratch folder $WORK"
$D synth --out w2 --scenes 2 --seed 5 --small --workers 1 > /dev/null 2>&1
peak() { grep "Maximum resident" "$1" | awk '{print int($6/1024) " MB"}'; }
say() { echo; echo "=== $*"; }

say "case 1a: a scene named with the absolute path of an existing folder holding a file"
mkdir -p victim && echo keep > victim/keep.txt

cp -r w2 c1
$PY - <<'PY'
import json, os
for t in ("scene", "splits"):
    p = f"c1/v1.0-synthetic/{t}.json"
    s = open(p).read().replace('"scene-0001"', json.dumps(os.path.abspath("victim")))
    open(p, "w").write(s)
PY
$D frames --dataroot c1 --version v1.0-synthetic --out c1/out --config tiny 2>&1 | grep -v "^INFO\|it/s\|scene/s" | tail -3; echo "rc=${PIPESTATUS[0]}"
echo "victim: $(ls victim) $(cat victim/keep.txt)"; ls c1/out

say "case 1b: scene name ../../x/evil"
cp -r w2 c1b
$PY - <<'PY'
for t in ("scene", "splits"):
    p = f"c1b/v1.0-synthetic/{t}.json"
    s = open(p).read().replace('"scene-0001"', '"../../x/evil"')
    open(p, "w").write(s)
PY
$D frames --dataroot c1b --version v1.0-synthetic --out c1b/out --config tiny 2>&1 | grep -v "^INFO\|it/s\|scene/s" | tail -3; echo "rc=${PIPESTATUS[0]}"
echo "outside: $(ls -d "$WORK/x" ../x 2>&1 | tr '\n' ' ')"
$D online --dataroot c1b --version v1.0-synthetic --scene ../../x/evil --lss none --model none --out c1b/online 2>&1 | tail -1
$D inspect --dataroot c1b --version v1.0-synthetic --out c1b/pics 2>&1 | grep SKIPPED

say "case 2: train on a store with one fut_flow shard file deleted"
cp -r w2 c2
$D frames --dataroot c2 --version v1.0-synthetic --out c2/frames --config tiny > /dev/null 2>&1
$D shards --frames c2/frames --out c2/store.zarr --config tiny > /dev/null 2>&1
rm "$(find c2/store.zarr/train -path '*fut_flow/c/*' -type f | head -1)"
$D verify c2/store.zarr 2>&1 | tail -2
$D train --store c2/store.zarr --out c2/run --config tiny --max-steps 1 2>&1 | tail -1; echo "rc=${PIPESTATUS[0]}"; ls c2/run 2>&1 | head -1

say "case 3: two sample_annotation records with one token, other translations"
cp -r w2 c3
$PY - <<'PY'
import json
p = "c3/v1.0-synthetic/sample_annotation.json"
r = json.load(open(p)); twin = json.loads(json.dumps(r[0])); twin["translation"][0] += 2.0; r.append(twin)
json.dump(r, open(p, "w"))
PY
$D frames --dataroot c3 --version v1.0-synthetic --out c3/out --config tiny 2>&1 | tail -1; echo "rc=${PIPESTATUS[0]}"; ls c3/out 2>&1 | head -1

say "case 4: two frames runs into one folder at once, one with n_particles=30000"
cp -r w2 c4
($D frames --dataroot c4 --version v1.0-synthetic --out c4/out --config tiny > c4/a.log 2>&1; echo "a rc=$?" >> c4/a.log) &
sleep 4
$D frames --dataroot c4 --version v1.0-synthetic --out c4/out --config tiny --set dogm.n_particles=30000 > c4/b.log 2>&1; echo "b rc=$?" >> c4/b.log
wait
tail -1 c4/a.log; grep -v "^INFO\|it/s" c4/b.log | tail -2
$PY -c "import json; print('frames_config n_particles:', json.load(open('c4/out/frames_config.json'))['dogm_config']['n_particles'])"

say "case 5: frames --config tiny, delete scene-0002, rerun with the defaults"
cp -r w2 c5
$D frames --dataroot c5 --version v1.0-synthetic --out c5/out --config tiny > /dev/null 2>&1
rm -rf c5/out/scene-0002
cp c5/out/frames_config.json c5/before.json
$D frames --dataroot c5 --version v1.0-synthetic --out c5/out 2>&1 | tail -1; echo "rc=${PIPESTATUS[0]}"
cmp c5/before.json c5/out/frames_config.json && echo "frames_config.json unchanged"; ls c5/out

say "case 6: a 30 KB zstd chunk that inflates to 1e9 bytes"
cp -r c2 c6
rm -rf c6/run c6/store.zarr
$D shards --frames c6/frames --out c6/store.zarr --config tiny > /dev/null 2>&1
$PY - <<'PY'
import glob, os, numpy as np, google_crc32c
store = "c6/store.zarr"
shard = sorted(glob.glob(f"{store}/train/*/fut_flow/c/**/*", recursive=True))
shard = [s for s in shard if os.path.isfile(s)][0]
claimed, block = 10**9, 128 * 1024
frame = bytearray((0xFD2FB528).to_bytes(4, "little") + bytes([0xE0]) + claimed.to_bytes(8, "little"))
left = claimed
while left:
    n = min(block, left); left -= n
    frame += ((n << 3) | 2 | (0 if left else 1)).to_bytes(3, "little") + b"\0"
frame = bytes(frame)
data = open(shard, "rb").read()
import json
scene_dir = shard.split("/fut_flow/")[0]
n_chunks = json.load(open(f"{scene_dir}/zarr.json"))["attributes"]["n_samples"]  # one chunk a sample
# the shard index at the end: n x (offset, length) uint64, then its crc32c
index = np.frombuffer(data[-4 - 16 * n_chunks : -4], "<u8").reshape(-1, 2).copy()
chunks = [data[o : o + l] for o, l in index]
chunks[0] = frame + np.uint32(google_crc32c.value(frame)).tobytes()
body, offsets = b"", []
for c in chunks:
    offsets.append((len(body), len(c))); body += c
idx = np.array(offsets, "<u8").tobytes()
open(shard, "wb").write(body + idx + np.uint32(google_crc32c.value(idx)).tobytes())
print("bomb chunk:", len(chunks[0]), "bytes; shard", os.path.getsize(shard), "bytes")
PY
/usr/bin/time -v $D verify c6/store.zarr > c6/verify.log 2> c6/verify.time; echo "rc=$?"; grep -m1 "claims" c6/verify.log; echo "verify peak $(peak c6/verify.time)"
/usr/bin/time -v $D train --store c6/store.zarr --out c6/run --config tiny --max-steps 1 > c6/train.log 2> c6/train.time; echo "rc=$?"; grep "^error" c6/train.time | cut -c1-240; echo "train peak $(peak c6/train.time)"

say "case 7: a sparse 2 GB .pcd.bin"
cp -r w2 c7
f=$(ls c7/samples/LIDAR_TOP/*.pcd.bin | head -1); rm "$f"; truncate -s 2000000000 "$f"; du -h "$f"
/usr/bin/time -v $D frames --dataroot c7 --version v1.0-synthetic --out c7/out --config tiny > c7/f.log 2> c7/f.time; echo "rc=$?"
grep -o "LiDAR file holds[^;]*" c7/out/failures.json | head -1; echo "peak $(peak c7/f.time)"
