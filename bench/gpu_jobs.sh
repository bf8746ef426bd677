#!/usr/bin/env bash
# The GPU measurements of BENCHMARKS.md as named jobs, each under its own time limit, so a short stay on a
# GPU machine can run the most valuable ones first and keep whatever finished:
#
#     bash bench/gpu_jobs.sh eval sim train_post          # results in $OUT, or ./gpu_results
#     bash bench/gpu_jobs.sh list
#
# Each job writes <job>.json (the bench's --out file: {out} in its command) and <job>.log, and
# appends "<job> rc=N seconds=S" to jobs.txt; a job that hits its limit ends with rc=124 and the next
# one starts.
set -u
cd "$(dirname "$0")/.."
results="${OUT:-gpu_results}"
mkdir -p "$results"
export PYTHONPATH="${PYTHONPATH:+$PYTHONPATH:}$PWD" PYTHONUNBUFFERED=1
# NVLink multicast stays off (the device image's setting, kept for multi-GPU jobs): it can take shared GPUs down.
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1

# No GEMM autotuning: the qwen05b training step did not finish compiling in 235 s with it.
no_autotune="--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false"
# Command buffers (CUDA graphs) also over while loops and conditionals, not only straight-line code.
graphs="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"

declare -A limit command flags
job() { limit[$1]=$2; flags[$1]=$3; command[$1]=$4; }
job eval        400 "" "bench/eval.py --variant qwen05b --policies expert,learned --batches 64,256 --steps 10 --repeats 2 --out {out}"
# The policy-free baseline alone, up to batch 1,024: every frame rendered at 224 px, disturbed and read.
job eval_expert 300 "" "bench/eval.py --policies expert --batches 64,256,1024 --steps 10 --repeats 2 --out {out}"
# Both policies at batch 256 in one process: the learned row and its policy-free baseline side by side.
job eval_256    220 "" "bench/eval.py --variant qwen05b --policies expert,learned --batches 256 --steps 10 --repeats 2 --out {out}"
# The learned policy in the loop at batch 1,024, with its policy-free baseline in the same process.
job eval_1024   330 "" "bench/eval.py --variant qwen05b --policies expert,learned --batches 1024 --steps 10 \
--repeats 2 --out {out}"
job sim         300 "" "bench/sim.py --batches 256,1024 --steps 10 --repeats 2 --out {out}"
job sim_render  290 "" "bench/sim.py --batches 64,256,1024 --steps 10 --repeats 2 --render_only --out {out}"
job train_post  500 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 16 32 --out {out}"
# Unrolled against scanned at batch 8, the one batch both were compiled for an H100 on the CPU: 9,787 against 14,982
# kernels (BENCHMARKS.md, Training).
job train_post_b8 400 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 8 --profile 2 \
--out {out}"
# Unrolled, no remat, at the largest batch an H100 holds: bench/gpu_compile.py --train planned 61.0 and 62.6 GiB
# peaks at 32 and 48 (77.2 at 64), more than the 75% of the card JAX takes by default (the training jobs take 95%).
# Batch 48 ran out of memory (one 55 GiB allocation failed), so 32 is the largest.
job train_post_fit 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 32 \
--profile 2 --out {out}"
# Stage 1 unrolled, no remat: planned peaks 60.3 and 62.1 GiB at batches 32 and 48 (79.5 at 64, too much).
job train_pre   300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage pretrain --batches 32 --profile 2 \
--out {out}"
# Layer stacks as lax.scan: one compiled layer per stack instead of ~90; does the step then compile in time to autotune?
# (Without autotuning it compiled in under 50 s on the H100; batch 16 ran out of memory without remat.)
job train_scan  400 "" "bench/train_step.py --variant qwen05b --stage post_train --batches 8 --scan-layers --out {out}"
# Batches from bench/train_memory.py's count (BENCHMARKS.md): full remat keeps 3-6 GiB of residuals at
# batches 16-64 beside 16.8 GiB of state; keeping the weight matmuls' outputs, 10 GiB at 16 and 17 GiB at 32.
job train_remat 400 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 16 32 64 --scan-layers --remat --profile 2 --out {out}"
# Remat keeping the weight matmuls' outputs: less recomputation than full remat, for the batches it lets fit.
job train_remat_dots 400 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 16 32 --scan-layers --remat --remat-policy dots_with_no_batch_dims_saveable --profile 2 --out {out}"
job train_pre_scan 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage pretrain --batches 8 16 --scan-layers --profile 2 --out {out}"
# Stage 1 the same way: batch 64 plans 64.7 GiB with cuDNN's attention (79.5 with XLA's).
job train_pre_cudnn 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage pretrain --batches 64 \
--attention cudnn --profile 2 --out {out}"
# GEMM autotuning back on with Triton's GEMMs still off, so only cuBLAS's algorithms are timed (with Triton's,
# the step did not compile in 235 s).
job train_autotune 300 "--xla_gpu_enable_triton_gemm=false" "bench/train_step.py --variant qwen05b --stage post_train \
--batches 32 --out {out}"
# The H200 profile of train_post_fit had the card idle 14% of the step, and one CUDA graph of 2,256
# kernels beside ~9,000 launched one by one: command buffers over every kind XLA can capture.
job train_graphs 300 "$no_autotune $graphs" "bench/train_step.py --variant qwen05b --stage post_train --batches 32 \
--profile 2 --out {out}"
# cuDNN's fused attention keeps no probabilities for the backward pass: compiled for an H100 on the CPU, batches 48 and
# 64 plan 59.4 and 61.0 GiB (XLA's attention: 64.2 at 48, 77.2 at 64), and 10,027 kernels at 48 against 12,370.
job train_cudnn 450 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 48 64 \
--attention cudnn --profile 2 --out {out}"
# cuDNN's attention at batch 64 (4% idle on an H200) with command buffers over every kind.
job train_cudnn_graphs 300 "$no_autotune $graphs" "bench/train_step.py --variant qwen05b --stage post_train \
--batches 64 --attention cudnn --profile 2 --out {out}"
# The largest post-training batch on an H200 with cuDNN's attention, no profile: JAX's side of the comparison with
# torch_train_compile. 121 s to draw and compile on one H200, over 200 s on another, hence 300 s. On an H100 it
# planned 61.0 GiB compiled on the CPU, but ran out of memory (a 53.26 GiB allocation): there train_fit_h100 and
# torch_train_compile_h100, at batch 48, are the pair.
job train_fit 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 64 \
--attention cudnn --out {out}"
job train_fit_h100 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 48 \
--attention cudnn --out {out}"
# train_fit with each ViT's q, k and v from three matmuls (layers.SPLIT_PROJECTION_ROWS at 4,096 rows; off by
# default). On an H200 it had not compiled after 200 s, where train_fit compiled in 121 s.
job train_fit_split 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 64 \
--attention cudnn --split-rows 4096 --out {out}"
# The same with command buffers off, so the profile splits by model part the 398 ms of the 2,404 cuBLAS and cuDNN
# calls a step (inside a CUDA graph a library kernel carries only the graph's name; XLA's fusions keep theirs).
job train_cudnn_parts 300 "$no_autotune --xla_gpu_enable_command_buffer=" "bench/train_step.py --variant qwen05b \
--stage post_train --batches 64 --attention cudnn --profile 2 --out {out}"
# XLA's own choices for the step (its DiT, attention and GEMMs), the baseline of the lever jobs below.
job inf_base    110 "" "bench/inference.py --variants qwen05b --batches 1 --parts --profile 5 --out {out}"
# inf_pallas_cudnn_cublaslt's three kernel levers, with DDIM unrolled into straight-line code that command buffers
# (CUDA graphs) take.
job inf_unrolled_graphs 180 "$graphs" "bench/inference.py --variants qwen05b --batches 1 --unroll-ddim --dit-kernels pallas \
--attention cudnn --gemms cublaslt --parts --profile 5 --out {out}"
job inf_cudnn   110 "" "bench/inference.py --variants qwen05b --batches 1 --attention cudnn --parts --profile 5 --out {out}"
# Each DiT attention as one Pallas (Triton) kernel instead of XLA's five or six (the sampler's 10 DDIM steps).
job inf_pallas  180 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels pallas --parts --profile 5 --out {out}"
# The fewest kernels compiled for an H100 (bench/gpu_compile.py: 2,886 against inf_base's 3,930): both levers.
job inf_pallas_cudnn 180 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels pallas --attention cudnn --parts --profile 5 --out {out}"
# And every matmul a cuBLASLt call with its epilogue (policy.gpu_compiler_options): 2,348 kernels compiled for an H100.
job inf_pallas_cudnn_cublaslt 180 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels pallas --attention cudnn \
--gemms cublaslt --parts --profile 5 --out {out}"
# The DiT's attentions as XLA's fused products and sums over 24 padded tokens (`--dit-kernels reduce`): 2,780 kernels
# compiled for an H100 against inf_base's 3,870; with the cuDNN backbone and cuBLASLt GEMMs besides, the fewest.
job inf_reduce  180 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels reduce --parts --profile 5 \
--out {out}"
# Unrolled, keeping the weight matmuls' outputs: batches 64 and 96 plan 47.4 and 61.1 GiB (gpu_compile.py --train
# --remat dots_with_no_batch_dims_saveable), twice the batch that fits without remat.
job train_remat_fit 500 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 64 96 \
--remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
# train_remat_fit's batch 64 with cuDNN's attention: the H100 fits only 48 without remat. With XLA's attention, remat
# at 64 took 0.806 s on one H200, against 0.572 s for cuDNN's without remat on another; batch 96 did not compile
# in the 500 s.
job train_remat_cudnn_fit 400 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 64 \
--attention cudnn --remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
# The same at batch 96 (0.940 s, 62.8 GiB on an H100), and stage 1 with cuDNN's attention at 96.
job train_remat_cudnn_96 300 "$no_autotune" "bench/train_step.py --variant qwen05b --stage post_train --batches 96 \
--attention cudnn --remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
job train_pre_remat_cudnn_96 280 "$no_autotune" "bench/train_step.py --variant qwen05b --stage pretrain --batches 96 \
--attention cudnn --remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
# train_remat_cudnn_96 with cuBLAS's algorithms autotuned (Triton's GEMMs still off): the H100's last lever on MFU.
job train_remat_cudnn_autotune 360 "--xla_gpu_enable_triton_gemm=false" "bench/train_step.py --variant qwen05b \
--stage post_train --batches 96 --attention cudnn --remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
# train_remat_cudnn_autotune (0.917 s, 39.9% of nominal on an H100) with each layer also keeping cuDNN's attention
# forward's outputs, so the backward pass does not rerun it. Batch 112 ran out of memory, so only 96.
job train_fa_autotune 400 "--xla_gpu_enable_triton_gemm=false" "bench/train_step.py --variant qwen05b \
--stage post_train --batches 96 --attention cudnn --remat --remat-policy dots_and_fused_attention_saveable \
--out {out}"
job train_pre_fa_autotune 300 "--xla_gpu_enable_triton_gemm=false" "bench/train_step.py --variant qwen05b \
--stage pretrain --batches 96 --attention cudnn --remat --remat-policy dots_and_fused_attention_saveable --out {out}"
# Stage 1 (only the columns before the action tokens reach the LM head) without remat, cuBLAS autotuned, Triton's
# GEMMs off, as train_fa_autotune. An H200 job: on an H100 it ran out of memory even at batch 64, where the CPU plan
# had 61.1 GiB; on an H200 batch 96 peaked at 96.0 GiB and 128 at 121.9 (41.4% and 42.8% of nominal).
job train_pre_autotune 400 "--xla_gpu_enable_triton_gemm=false" "bench/train_step.py --variant qwen05b \
--stage pretrain --batches 96 128 --attention cudnn --out {out}"
# Stage 1 the same way: batch 96 plans 64.7 GiB (no remat: 48 plans 62.1).
job train_pre_remat_fit 400 "$no_autotune" "bench/train_step.py --variant qwen05b --stage pretrain --batches 96 \
--remat --remat-policy dots_with_no_batch_dims_saveable --out {out}"
job inf_reduce_cudnn_cublaslt 180 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels reduce --attention cudnn \
--gemms cublaslt --parts --profile 5 --out {out}"
# The DiT's attentions four ways side by side in one process, on the same weights: XLA's matmuls and the "reduce"
# fusion, each with Triton and cuBLASLt GEMMs.
job inf_dit_gemms_ab 300 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels xla reduce --gemms xla cublaslt \
--out {out}"
# The fewest-kernel step with its CUDA graphs serial (XLA's default) and concurrent (`--graphs`: independent
# kernels, such as DINOv2's and SigLIP's, may run at once), one process, same weights.
job inf_graphs_ab 240 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels reduce --attention cudnn \
--gemms cublaslt --graphs serial concurrent --out {out}"
# llama7b with each DiT attention, one process: 3,998 against 2,908 kernels compiled for an H100.
job inf_llama_dit_ab 300 "" "bench/inference.py --variants llama7b --batches 1 --dit-kernels xla reduce --out {out}"
# llama7b's fewest-kernel step, CUDA graphs serial and concurrent: 2,382 kernels compiled for an H100 (4,290 ran on
# the H200 with XLA's DiT, attention and GEMMs).
job inf_llama_graphs_ab 300 "" "bench/inference.py --variants llama7b --batches 1 --dit-kernels reduce --attention cudnn \
--gemms cublaslt --graphs serial concurrent --out {out}"
# XLA's dot merger copies the weights it joins every step (3.0 GiB written a llama7b step, 0.46 GiB qwen05b:
# bench/gpu_compile.py's argument_concatenations); `--dots separate`, the default, keeps the matmuls
# apart. Both ways, the fewest-kernel step, one process per variant's weights.
job inf_dots_ab 420 "" "bench/inference.py --variants llama7b qwen05b --batches 1 --dit-kernels reduce \
--attention cudnn --gemms cublaslt --dots separate merged --out {out}"
# The parameters in Policy's inference layout (`--layout inference`: the LLM's q/k/v and gate/up
# joined once at load, DINOv2's layer scales folded in) against the stored layout, each with XLA's dot merger off and
# on (on, it joins the stored q/k/v again by copying the weights every step): four programs of qwen05b's
# fewest-kernel step, one process, one set of weights ...
job inf_qwen_layout_dots 230 "" "bench/inference.py --variants qwen05b --batches 1 --dit-kernels reduce --attention cudnn \
--gemms cublaslt --layout inference stored --dots separate merged --out {out}"
# ... and llama7b's, whose merged q/k/v copies were 3.0 GiB a step.
job inf_llama_layout_dots 330 "" "bench/inference.py --variants llama7b --batches 1 --dit-kernels reduce --attention cudnn \
--gemms cublaslt --layout inference stored --dots separate merged --out {out}"
# Policy's defaults (auto attention: cuDNN's on the GPU; the "auto" DiT: Pallas's on the GPU) at batches 1, 8 and
# 64; run `inf_batches torch_inf` in one call for the PyTorch rows beside them.
job inf_batches 240 "" "bench/inference.py --variants qwen05b --batches 1 8 64 --attention cudnn \
--gemms cublaslt --out {out}"
# The DiT's attentions as fused products and sums against XLA's matmuls, at each batch: where the one overtakes the
# other is `dit.REDUCE_MAX_SEQUENCES`, "auto"'s switch off a GPU (between batch 8 and 16 on one H200).
job inf_dit_batches 420 "" "bench/inference.py --variants qwen05b --batches 1 8 12 16 32 64 --dit-kernels reduce xla \
--attention cudnn --gemms cublaslt --out {out}"
# The DiT's attentions four ways at batches 8 and 64, one process: on one H200 "pallas" (one small
# program per sequence and head) took 21.64 / 102.27 ms, "cudnn" 24.79 / 103.46, "reduce" 26.09 / 125.98 and "xla"
# 26.38 / 104.56, so the "auto" DiT is "pallas" on a GPU.
job inf_dit_cudnn 420 "" "bench/inference.py --variants qwen05b --batches 8 64 --dit-kernels reduce xla cudnn pallas \
--attention cudnn --gemms cublaslt --out {out}"
# Where batch 64's time goes: Policy's
# defaults, the backbone and sampler timed alone, the traced steps split by model part and kernel kind (command
# buffers off, so that each cuBLAS and cuDNN call is named in the trace).
job inf_b64_parts 240 "--xla_gpu_enable_command_buffer=" "bench/inference.py --variants qwen05b --batches 64 \
--dit-kernels reduce --attention cudnn --gemms cublaslt --parts --profile 3 --out {out}"
# inf_b64_parts at batch 8, where torch.compile once led by the most (23.99 against 28.66 ms on one H200).
job inf_b8_parts 200 "--xla_gpu_enable_command_buffer=" "bench/inference.py --variants qwen05b --batches 8 \
--dit-kernels reduce --attention cudnn --gemms cublaslt --parts --profile 3 --out {out}"
# inf_batches's batch 64 with each ViT's q, k and v from three matmuls (layers.SPLIT_PROJECTION_ROWS at 4,096
# rows; off by default): `inf_batches inf_batches_split` times it against the default on one machine.
job inf_batches_split 150 "" "bench/inference.py --variants qwen05b --batches 64 --dit-kernels reduce \
--attention cudnn --gemms cublaslt --split-rows 4096 --out {out}"
# The host's cost of handing the weights over, per call, as arguments against closed over (hoisted constants).
job dispatch     90 "" "bench/dispatch.py --variants qwen05b llama7b --out {out}"
# The host's share at batches 1 and 8: each row's step again, closing over its weights, which JAX then hands to the
# program as hoisted constants (prepared once) instead of checking the ~1,000 parameter buffers on every call.
job inf_closed  300 "" "bench/inference.py --variants qwen05b --batches 1 8 --attention cudnn --gemms cublaslt \
--closed-params --out {out}"
# Policy's defaults at batch 1 under the profiler: how much of the step the card itself is busy (busy_ms), on an H100.
job inf_profile 150 "" "bench/inference.py --variants qwen05b --batches 1 --attention cudnn --gemms cublaslt \
--profile 5 --out {out}"
# inf_profile with command buffers off, so the trace names each cuBLASLt, cuDNN and Pallas kernel: compiled for an H100
# on the CPU, those are 1,367 of the step's 2,134 operations (994 of them the DiT's), the ones inf_profile's trace left
# unnamed inside CUDA graphs (1,590 kernels, 7.49 of its 8.98 busy ms on an H100).
job inf_profile_parts 150 "--xla_gpu_enable_command_buffer=" "bench/inference.py --variants qwen05b --batches 1 \
--attention cudnn --gemms cublaslt --profile 5 --out {out}"
job inf_llama   240 "" "bench/inference.py --variants llama7b --batches 1 8 64 --out {out}"
# torch.compile's first step takes 86-111 s a batch on an H200, so the compiled rows get a job of their
# own: at 240 s with eager beside them, the job ended before compiled batch 64.
job torch_inf   360 "" "bench/torch_baseline.py --variants qwen05b --batches 1 8 64 --modes compile --out {out}"
# torch.compile's side of inf_b8_parts and inf_b64_parts: the step, then its backbone and its sampler alone, with the
# step's own compiled graphs. On one warm machine, `inf_b8_parts inf_b64_parts` then this job split the batch-8 and -64
# gaps between the two halves.
job torch_inf_parts 330 "" "bench/torch_baseline.py --variants qwen05b --batches 8 64 --modes compile --parts \
--out {out}"
job torch_eager 200 "" "bench/torch_baseline.py --variants qwen05b --batches 1 8 64 --modes eager --out {out}"
job torch_llama 300 "" "bench/torch_baseline.py --variants llama7b --batches 1 8 --modes compile --out {out}"
job torch_train 400 "" "bench/torch_baseline.py --train --train_batches 16 32 --out {out}"
# torch.compile alone at train_fit's batch, 64. Its first step compiled in 230 s on an H200; run right after
# train_fit on the same machine (their limits sum past 600 s, so as two commands), both sides of the training
# comparison.
job torch_train_compile 420 "" "bench/torch_baseline.py --train --train_batches 64 --modes compile --out {out}"
# At train_fit_h100's batch: its first step compiled in 271 s on an H100.
job torch_train_compile_h100 420 "" "bench/torch_baseline.py --train --train_batches 48 --modes compile --out {out}"
# torch.compile with every block checkpointed, at train_fa_autotune's batch (JAX's best H100 step, 40.4% MFU): the
# PyTorch user's way to that batch, and the other side of the H100's training comparison (one call each, same machine).
job torch_train_ckpt_h100 560 "" "bench/torch_baseline.py --train --train_checkpointing --train_batches 96 \
--modes compile --out {out}"
# The single-GPU baseline of the scaling run; on a multi-GPU machine, the whole run with its checks.
job scale_base  500 "$no_autotune" "bench/scaling.py --config qwen05b --devices 1 --per_device_batch 16 --check_steps 0 --out {out}"
job scaling     600 "$no_autotune" "bench/scaling.py --config qwen05b --devices 1,2,4,8 --per_device_batch 16 --fsdp 8 --check_steps 3 --out {out}"

if [ "$#" -eq 0 ] || [ "$1" = list ]; then
  for name in "${!limit[@]}"; do echo "$name ${limit[$name]}s: python ${command[$name]}"; done | sort
  exit 0
fi
for name in "$@"; do
  if [ -z "${limit[$name]+set}" ]; then
    echo "gpu_jobs.sh: unknown job '$name'; 'bash bench/gpu_jobs.sh list' names them." >&2
    exit 2
  fi
done
# A GPU machine whose JAX cannot reach the card would time every job on the CPU: stop instead.
if command -v nvidia-smi > /dev/null && ! python -c "import jax, sys; sys.exit(jax.default_backend() != 'gpu')" \
    > "$results/backend.log" 2>&1; then
  echo "gpu_jobs.sh: nvidia-smi sees a GPU but JAX runs on the CPU; see $results/backend.log." >&2
  exit 3
fi
for name in "$@"; do
  start=$(date +%s)
  # Training jobs may use 95% of the card; the others keep JAX's default share, which leaves PyTorch's jobs room.
  case $name in train_*|scal*) fraction=0.95 ;; *) fraction=0.75 ;; esac
  # Only the current name: given both, jax 0.11's CUDA plugin refuses to start and JAX falls back to the CPU.
  unset XLA_PYTHON_CLIENT_MEM_FRACTION
  export XLA_CLIENT_MEM_FRACTION=$fraction
  XLA_FLAGS="${flags[$name]}" timeout "${limit[$name]}" python ${command[$name]//\{out\}/$results/$name.json} \
    > "$results/$name.log" 2>&1
  echo "$name rc=$? seconds=$(( $(date +%s) - start ))" | tee -a "$results/jobs.txt"
done
