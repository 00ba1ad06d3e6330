#!/usr/bin/env bash
# What the GPU measurements in the notes ran, on the device machine (CUDA + PyTorch, no Rust).
# Usage: tools/device/h100.sh STAGE...   with STAGE in: check prune smoke opt warm tuned sparse base profile blocks products phases waits alloc ncu torch train pretrain real nccl nccl-test
# Expects the release binary, xz-compressed, at .device/bin/corrmoe-launch.xz (optionally an
# earlier build to compare with at .device/bin/base.xz, and the build with autotuning for the
# stage `tuned` at .device/bin/autotune.xz) and a copy of ../shared/tools/torch-ref at
# .device/torch-ref (all git-ignored, carried; tools/device/prepare.sh makes them). Results go to $OUT.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"

# NVRTC compiles cubecl's CUDA C++ at run time and needs CUDA's headers.
nvcc=$(command -v nvcc || echo /usr/local/cuda/bin/nvcc)
export CUDA_PATH="${CUDA_PATH:-$(dirname "$(dirname "$(readlink -f "$nvcc")")")}"
echo "CUDA_PATH=$CUDA_PATH"; ls "$CUDA_PATH/include/cuda.h" || echo "no CUDA headers under $CUDA_PATH"
# cudarc opens libnccl.so; PyTorch's wheel ships libnccl.so.2 only.
nccl_dir=$(python3 -c 'import nvidia.nccl, os; print(os.path.join(list(nvidia.nccl.__path__)[0], "lib"))' 2>/dev/null)
[ -f "$nccl_dir/libnccl.so.2" ] || nccl_dir=$(dirname "$(find / -name libnccl.so.2 -path '*site-packages*' 2>/dev/null | head -1)")
echo "NCCL from $nccl_dir"
mkdir -p /tmp/nccl && ln -sf "$nccl_dir/libnccl.so.2" /tmp/nccl/libnccl.so
# The binary links libhdf5 dynamically and the image may lack it: .device/lib carries it (or
# .device/lib.txz, compressed by prepare.sh).
if [ ! -d .device/lib ] && [ -f .device/lib.txz ]; then mkdir -p .device/lib && tar -xJf .device/lib.txz -C .device/lib; fi
export LD_LIBRARY_PATH="/tmp/nccl:$PWD/.device/lib:${LD_LIBRARY_PATH:-}"
export NCCL_NVLS_ENABLE=0
BIN=/tmp/corrmoe-launch BASE=/tmp/corrmoe-base
[ -x $BIN ] || xz -dc .device/bin/corrmoe-launch.xz > $BIN && chmod +x $BIN
[ -f .device/bin/base.xz ] && { [ -x $BASE ] || xz -dc .device/bin/base.xz > $BASE && chmod +x $BASE; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

# cubecl keeps compiled kernels (PTX; switched on here by cubecl.toml) and autotune results under
# target/environment. It is saved to $OUT after every stage, xz-compressed in parts of 15 MiB
# ($OUT takes files of at most 16 MiB; the tar was 50 MiB after 330 kernels); moved to .device/
# and carried, the parts spare the next machine the kernels and tunings of this one (a first
# step at B=32, N=2000 spends minutes tuning the matrix products: docs/performance.md).
# Every compilation and tuning decision is logged (one line each) to $OUT/cubecl.log, so the notes
# can say where first steps spend their time; `cubecl_toml EXTRA` appends sections (the profile).
cubecl_toml() {
  printf '[compilation]\ncache = true\n[compilation.logger]\nlevel = "basic"\nfile = "%s"\nappend = true\n' "$OUT/cubecl.log" > cubecl.toml
  printf '[autotune.logger]\nlevel = "minimal"\nfile = "%s"\nappend = true\n%s' "$OUT/cubecl.log" "${1:-}" >> cubecl.toml
}
cubecl_toml
if ls .device/cubecl-env.txz.part-* >/dev/null 2>&1; then
  mkdir -p target && cat .device/cubecl-env.txz.part-* | xz -dc | tar -x -C target
  echo "cubecl cache from an earlier machine: $(du -sh target/environment | cut -f1)"
fi
save_cache() {
  # SAVE_CACHE=0: nothing comes back but the results (a call that needs no second machine's start)
  [ "${SAVE_CACHE:-1}" = 1 ] && [ -d target/environment ] || return 0
  rm -f "$OUT"/cubecl-env.txz.part-*
  tar -cf - -C target environment | xz -T0 -3 | split -b 15M - "$OUT/cubecl-env.txz.part-"
}

# The paper's model on synthetic data (B = 32, N = 2000), for the training runs.
SYN=(--set 'data.source="synthetic"' --set data.n=2000 --set data.synthetic.train_pairs=256
     --set data.synthetic.val_pairs=8 --set train.iterations=30 --set train.log_every=10
     --set train.val_every=100000 --set train.checkpoint_every=100000 --set train.ess_start=0)

for stage in "$@"; do
  echo "=== $stage"
  case $stage in
    check)
      # The network's outputs, loss and gradients on the GPU against the CPU (same weights, batch).
      timeout ${CHECK_LIMIT:-200} $BIN check --device cuda --set model.clusters=50 2>&1 | tee "$OUT/check.txt" ;;
    prune)
      # The shipped model's pruning on the GPU against the CPU, on the temple pairs: `prune` is
      # what `match --images` and `prune-database` call. The share of equal mask entries.
      for d in cpu cuda; do
        timeout ${PRUNE_LIMIT:-120} $BIN prune models/corrmoe-compact-real.safetensors \
          --input tests/fixtures/realpairs/temple_ring-sift-2000-test.hdf5 --device $d \
          --output /tmp/prune_$d.json 2>&1 | tail -2
      done | tee "$OUT/prune.txt"
      python3 -c 'import json
a, b = (json.load(open(f"/tmp/prune_{d}.json"))["pairs"] for d in ("cpu", "cuda"))
same = sum(x == y for p, q in zip(a, b) for x, y in zip(p["mask"], q["mask"]))
total = sum(len(p["mask"]) for p in a)
print(f"cuda mask equal to cpu on {same} of {total} correspondences ({100 * same / total:.2f} %)")' \
        2>&1 | tee -a "$OUT/prune.txt" ;;
    smoke)
      # A small model and batch: does the CUDA path run at all, and how long do first steps take
      # (kernel compilation and autotuning happen there; the bench reports every step).
      # Both dispatches: sparse gives the experts data-dependent shapes every step, so steps that
      # stay slow under sparse only would point at per-shape compilation or tuning.
      for d in ${SMOKE_DISPATCH:-sparse dense}; do
        timeout 100 $BIN bench --device cuda --batch 2 --n 500 --steps 4 --warmup 2 \
          --set model.clusters=50 --set "model.dispatch=\"$d\"" 2>&1 | tee "$OUT/smoke_$d.txt"
      done ;;
    opt)
      # The default configuration (dispatch "auto": dense on the GPU). The first steps compile and
      # tune every kernel: in one session 150 s did not reach the table. nvidia-smi samples the
      # GPU's utilization every 200 ms meanwhile; report.py averages it over the timed steps (bench
      # prints their times since launch, and the launch's clock is kept beside the samples).
      nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader,nounits \
        -lms 200 > "$OUT/smi_opt.csv" 2>/dev/null & smi=$!
      date +%s.%N > "$OUT/launch_opt.txt"
      timeout ${OPT_LIMIT:-400} $BIN bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3 \
        --json "$OUT/corrmoe_bench.json" 2>&1 | tee "$OUT/corrmoe_bench.txt"
      kill $smi ;;
    warm)
      # The same bench again: kernels from the cache that `opt` wrote (PTX, and autotune results).
      timeout ${WARM_LIMIT:-150} $BIN bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3 \
        --json "$OUT/warm_bench.json" 2>&1 | tee "$OUT/warm_bench.txt" ;;
    sparse)
      # The paper's sparse dispatch (each expert on its own tokens; shapes change every step).
      timeout ${SPARSE_LIMIT:-150} $BIN bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3 \
        --set 'model.dispatch="sparse"' --json "$OUT/sparse_bench.json" 2>&1 | tee "$OUT/sparse_bench.txt" ;;
    tuned)
      # The build with cubecl's autotuning (prepare.sh with AUTOTUNE=1), cold: its first step and,
      # if it gets there, its steady step against the default build's (`opt`).
      # Run outside the repository, so that its kernel cache (~/.cache/cubecl) is its own.
      mkdir -p /tmp/tuned && sed "s#$OUT/cubecl.log#$OUT/cubecl-tuned.log#" cubecl.toml > /tmp/tuned/cubecl.toml
      xz -dc .device/bin/autotune.xz > /tmp/corrmoe-tuned && chmod +x /tmp/corrmoe-tuned &&
        (cd /tmp/tuned && timeout ${TUNED_LIMIT:-300} /tmp/corrmoe-tuned bench --device cuda \
          --batch 32 --n 2000 --steps 10 --warmup 3 --json "$OUT/tuned_bench.json") 2>&1 |
        tee "$OUT/tuned_bench.txt" ;;
    base)
      # The same fixed-seed steps with the earlier build: its timing, and losses that must agree.
      timeout ${BASE_LIMIT:-120} $BASE bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3 \
        --json "$OUT/base_bench.json" 2>&1 | tee "$OUT/base_bench.txt" ;;
    profile)
      # The kernels cubecl's profiler times (a sync after each), summed by name over the steps. Its
      # log misses most launches (the matrix products, the plain reductions): the stage ncu times all.
      cubecl_toml "$(printf '[profiling.logger]\nlevel = "basic"\nfile = "%s"\n' /tmp/profile.log)"
      timeout ${PROFILE_LIMIT:-200} $BIN bench --device cuda --batch 32 --n 2000 \
        --steps ${PROFILE_STEPS:-2} --warmup 1 >/dev/null 2>&1
      cubecl_toml
      python3 tools/device/profile_summary.py /tmp/profile.log | tee "$OUT/profile.txt" ;;
    blocks)
      # Fusion's blocks by kind, with the time its server spent in each (bench --blocks), and the
      # server's time in blocks against its time taking in the operations.
      timeout ${BLOCKS_LIMIT:-100} $BIN bench --device cuda --batch 32 --n 2000 --steps 3 --warmup 3 \
        --blocks ${BLOCKS_TOP:-40} 2>&1 | grep -v "^bench: \(infer\|prune\)" | tee "$OUT/blocks.txt" ;;
    products)
      # cubek's matrix-product routines (burn-cubecl's autotune candidates on tensor cores, and the
      # default) on the network's largest products at B=32, N=2000: bench --products.
      timeout ${PRODUCTS_LIMIT:-300} $BIN bench --device cuda --batch 32 --n 2000 --products \
        --steps ${PRODUCTS_REPS:-10} 2>&1 | tee "$OUT/products.txt" ;;
    phases)
      timeout 100 $BIN bench --device cuda --batch 32 --n 2000 --steps 5 --warmup 2 --phases \
        2>&1 | grep -E "^\|" | tee "$OUT/phases.txt" ;;
    waits)
      # Where the host's threads wait in the timed training steps (tools/device/waits.py samples
      # /proc: the device images have no perf), with cubecl's memory and streaming loggers on
      # stderr, counted per step: new pages, pool cleanups, waits between streams.
      cubecl_toml "$(printf '[memory.logger]\nlevel = "basic"\nstderr = true\n[streaming.logger]\nlevel = "basic"\nstderr = true\n')"
      timeout ${WAITS_LIMIT:-150} python3 tools/device/waits.py --from 'bench: train 4/' \
        --to 'bench: infer 1/' --log /tmp/waits.log -- $BIN bench --device cuda --batch 32 --n 2000 \
        --steps 6 --warmup 3 2>&1 | tee "$OUT/waits.txt"
      cubecl_toml ;;
    alloc)
      # cubecl's CUDA pools on CUDA's stream-ordered allocator instead of its default synchronous
      # one (cuMemAlloc/cuMemFree, whose free waits for the whole device).
      cubecl_toml "$(printf '[memory.cuda]\nallocator = "async"\n')"
      timeout ${ALLOC_LIMIT:-100} $BIN bench --device cuda --batch 32 --n 2000 --steps 10 --warmup 3 \
        --json "$OUT/alloc_bench.json" 2>&1 | tee "$OUT/alloc_bench.txt"
      cubecl_toml ;;
    ncu)
      # Every kernel's own GPU time (Nsight Compute, one metric, kernels one at a time, no cache
      # flush or clock lock) over bench's warm-up step and one timed step: the launches in order
      # come back as ncu.csv.xz, the timed training step's kernels by kind in ncu.txt.
      ncu=$(command -v ncu || ls /usr/local/cuda*/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
      timeout ${NCU_LIMIT:-400} "$ncu" --metrics gpu__time_duration.sum --launch-count ${NCU_LAUNCHES:-12000} \
        --cache-control none --clock-control none --csv --page raw --log-file /tmp/ncu.csv \
        $BIN bench --device cuda --batch 32 --n 2000 --steps 1 --warmup 1 2>&1 |
        grep -v "^bench: \(infer\|prune\)" | tail -20 | tee "$OUT/ncu.txt"
      python3 tools/device/ncu_summary.py /tmp/ncu.csv 2>&1 | tee -a "$OUT/ncu.txt"
      xz -T0 -6 -c /tmp/ncu.csv > "$OUT/ncu.csv.xz" ;;
    torch)
      # CLNet's own files for the mode clnet (never committed): carried in .device/peers/clnet.
      export CLNET_PEER_DIR="${CLNET_PEER_DIR:-$PWD/.device/peers/clnet}"
      PYTHONUNBUFFERED=1 timeout $((${TORCH_BUDGET:-500} + 30)) python3 .device/torch-ref/bench.py \
        --B 32 --N 2000 --modes "${TORCH_MODES:-tf32+dense,tf32,compile+tf32,clnet+tf32}" --steps 20 \
        --budget_s "${TORCH_BUDGET:-500}" --json "$OUT/torch_bench.json" 2>&1 | tee "$OUT/torch_bench.txt" ;;
    nccl)
      # The same 30 iterations in one process (no collective) and as a world of one through NCCL.
      timeout 75 $BIN experiments/yfcc.toml --device cuda "${SYN[@]}" --set 'run.dir="/tmp/solo"' \
        2>&1 | grep -E "iter|error|finished" | tee "$OUT/solo.txt"
      timeout 75 $BIN experiments/yfcc.toml --device cuda --nproc-per-node 1 "${SYN[@]}" \
        --set 'run.dir="/tmp/nccl"' 2>&1 | grep -E "iter|error|finished|launcher" | tee "$OUT/nccl.txt" ;;
    train)
      # A real run through the launcher: NCCL world of one, the shipped quickstart on the GPU,
      # then eval of its checkpoint on the GPU.
      rm -rf /tmp/qs
      timeout ${TRAIN_LIMIT:-150} $BIN experiments/quickstart.toml --device cuda --nproc-per-node 1 \
        --set 'run.dir="/tmp/qs"' --set train.iterations=${TRAIN_ITERS:-300} 2>&1 | tee "$OUT/train.txt" | grep -vE "^\[rank 0\] +iter" | tail -20
      ls -la /tmp/qs/checkpoints | tee -a "$OUT/train.txt"
      $BIN synth --out /tmp/qs/val.hdf5 --pairs 32 --n 256 --seed 9 >/dev/null
      timeout 60 $BIN eval /tmp/qs --data /tmp/qs/val.hdf5 --device cuda 2>&1 | tee -a "$OUT/train.txt" | tail -8 ;;
    pretrain)
      # The shipped model's experiment on the GPU (issue 19): the launcher's SIGTERM at the time
      # limit writes a checkpoint; then the real-pair evaluation on the GPU. The run directory
      # (latest checkpoint, TensorBoard log, metrics) comes back split into 15 MiB parts
      # (pt.tar.part-*: $OUT takes files of at most 16 MiB); carried as .device/pt/, the next
      # call resumes it (`cat .device/pt/pt.tar.part-* | tar -x`; `export` makes the weights).
      # A new run starts from the shipped (CPU-trained) weights unless PRETRAIN_INIT is empty.
      rm -rf /tmp/pt && mkdir -p /tmp/pt
      init=${PRETRAIN_INIT-models/corrmoe-compact-synthetic.safetensors}
      start=(${init:+--set "train.init=\"$init\""})
      if ls .device/pt/pt.tar.part-* >/dev/null 2>&1; then
        cat .device/pt/pt.tar.part-* | tar -x -C /tmp/pt && start=(--resume)
        echo "resuming from $(ls /tmp/pt/checkpoints)"
      fi
      timeout ${PRETRAIN_LIMIT:-300} $BIN experiments/synthetic-pretrain.toml --device cuda \
        --nproc-per-node 1 --set 'run.dir="/tmp/pt"' --set train.batch_size=${PRETRAIN_BATCH:-16} \
        --set train.iterations=${PRETRAIN_ITERS:-1500} "${start[@]}" 2>&1 | tee "$OUT/pretrain.txt" | grep -vE "^\[rank 0\] +iter" | tail -20
      timeout 90 $BIN eval /tmp/pt --data tests/fixtures/realpairs/temple_ring-sift-2000-test.hdf5 \
        --device cuda --ransac --json "$OUT/pretrain_eval.json" 2>&1 | tee -a "$OUT/pretrain.txt" | tail -14
      # The run's own choice (best validation) as weights: best.corrmoe with Adam's state would
      # not fit the 8 files, and a resumed run keeps its best score, not this file.
      [ -f /tmp/pt/checkpoints/best.corrmoe ] && $BIN export /tmp/pt --best --out "$OUT/pretrain-best.safetensors" 2>&1 | tail -2
      last=$(ls /tmp/pt/checkpoints | grep '^ckpt-' | sort | tail -1)
      tar -C /tmp/pt -cf - config.resolved.toml metrics.jsonl tb "checkpoints/$last" | split -b 15M - "$OUT/pt.tar.part-" ;;
    real)
      # experiments/real-finetune.toml on the GPU: the shipped model fine-tuned on the real scenes
      # (tools/data/regenerate.sh; carried slim, optionally xz-compressed, as .device/data/ by
      # tools/device/slim_dump.py),
      # the checkpoint chosen by the held-out scene. The launcher's SIGTERM at the time limit
      # writes a checkpoint; the best weights and the validation log come back. REAL_ARGS: more
      # launcher arguments (e.g. "--set data.n=600" for a dump slimmed to 600 correspondences).
      for f in .device/data/*.hdf5.xz; do [ -f "$f" ] && xz -d -T0 "$f"; done
      rm -rf /tmp/rf
      timeout ${REAL_LIMIT:-300} $BIN experiments/real-finetune.toml --device cuda --nproc-per-node 1 \
        --set 'run.dir="/tmp/rf"' --set 'data.train=".device/data/real-train.hdf5"' \
        --set 'data.val=".device/data/real-val.hdf5"' --set train.iterations=${REAL_ITERS:-3000} \
        ${REAL_ARGS:-} 2>&1 | tee "$OUT/real.txt" | grep -vE "^\[rank 0\] +iter" | tail -20
      cp /tmp/rf/metrics.jsonl "$OUT/real-metrics.jsonl"
      $BIN export /tmp/rf --best --out "$OUT/real-best.safetensors" 2>&1 | tail -2 ;;
    nccl-test)
      # corrmoe-dist's NCCL tests (all-reduce values checked against the host mean; 25 MiB timed),
      # built here with `cargo test -p corrmoe-dist --features cuda --release --no-run` and carried
      # xz-compressed as .device/bin/nccl-test.xz.
      xz -dc .device/bin/nccl-test.xz > /tmp/nccl-test && chmod +x /tmp/nccl-test &&
        timeout ${NCCL_TEST_LIMIT:-90} /tmp/nccl-test --ignored nccl --nocapture --test-threads 1 2>&1 | tee "$OUT/nccl_test.txt" ;;
    *) echo "unknown stage $stage" ;;
  esac
  save_cache
done

# The table for docs/performance.md (card, cold and warm first step, steady ms/step, peak, PyTorch's
# modes and the ratio), also in the call's output.
[ -f "$OUT/corrmoe_bench.txt" ] && python3 tools/device/report.py "$OUT" | tee "$OUT/report.md"

# At most 8 files come back from $OUT: past that, the small ones (text, JSON, logs) go into one
# results.tar (`tar -xf results.tar` here).
if [ "$(ls "$OUT" | wc -l)" -gt 8 ]; then
  small=$(cd "$OUT" && find . -maxdepth 1 -type f -size -2M ! -name '*.part-*' -printf '%P\n')
  (cd "$OUT" && tar -cf results.tar $small && rm -f $small)
fi
ls -la "$OUT"
