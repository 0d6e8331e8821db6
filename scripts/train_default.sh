#!/usr/bin/env bash
# Trains the shipped default weights (python/ipfn_fast/weights/default.*) on the development
# meshes of ../shared/data/meshes. Resumable: rerun the same command and it continues exactly
# from $RUN_DIR/checkpoint.safetensors.
# Split of ../shared/data/meshes (fixed, written in the model card):
#   evaluation (never trained on, never validated on): EVAL_MESHES
#   validation (ReduceLROnPlateau and the best checkpoint): VAL_MESHES
#   training: every other mesh of the folder
# Run v3 (the v0.1 unit-sphere normalisation, noise 0-3 %, four sampling patterns, bf16
# autocast, each patch's loss divided by its input noise energy: --loss-balance noise)
# starts from the v0.1 lite weights: INIT_FROM=<v0.1 default.safetensors> for a new run
# (ignored once the run folder has a checkpoint). Without the balance (runs v2, with a
# patch radius, and v3_plain) the validation score got worse than v0.1's: low-noise
# patches weighed ~1/600 of 2.5 % ones in the plain mean and taught nothing (model card).
# Run v5_high (v0.4 session: a high-noise expert on the v3 data, noise 0.5-3 % only, the
# paper's loss, from v0.1) resumes with:
#   RUN_DIR=runs/v5_high LR=5e-5 LOSS_BALANCE=none scripts/train_default.sh \
#     --sigma-range 0.005,0.03 --low-share 0 --clean-share 0 \
#     --val-settings poisson:0.015,scanline:0.02 --seed 5
# (v0.1 scores 0.510 on those settings and seed: scripts/val_score.py ... --seed 5).
# v0.5: it flattened at that level by step 2050 and is closed; the committed checkpoint
# is step 1020's (its log.csv goes on to 2050: a resume from it repeats those steps).
# v0.6: run v6_high (from v5_high's best, noise 1.5-3 %, lr 3e-5, --threads 1 --snapshot-every
# 50; flags in docs/results/weights_experiments_v06.txt) got worse than its start over 600
# steps and was stopped at step 610: its log is committed, no checkpoint.
# v0.7: run v7_wide, the v0.1 weights widened to the medium widths with k = 16 (1.05 M
# parameters, ipfn_fast.nn.widen: the same function at step 0), on v0.1's own recipe
# (Poisson-disk only, noise 0.5-2 %, no range noise), ran with:
#   RUN_DIR=runs/v7_wide PRESET=medium LR=5e-5 LOSS_BALANCE=none VAL_EVERY=100 \
#     INIT_FROM=python/ipfn_fast/weights/default.safetensors scripts/train_default.sh \
#     --k 16 --widen --samplings poisson --sigma-range 0.005,0.02 --range-noise-share 0 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 20000
# (v0.1 scores 0.5641 on those settings and seed: scripts/val_score.py --weights default
# --settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7). Its first two attempts on
# the broadened v3 data (runs/v7_wide_lr1e-4, runs/v7_wide_lr3e-5: logs only) fell to
# 0.759 and 0.691 at step 100 and were stopped. It reached v0.1's level (0.565 at step
# 1300, --set-lr 2e-5 at step 408) and flattened by step 1800; closed, log committed.
# v0.8: run v8_medium, the medium preset with k = 16 from scratch (identity start) on the
# broadened samplings with noise 0.5-2.5 % and the paper's loss, BatchNorm statistics
# re-estimated on 32 batches before every validation (--norm-batches' default). Its first
# attempt (bf16, 1700 steps, best 0.614 at step 1500) was lost with its machine before its
# checkpoint was committed (its numbers are in the model card); restarted 2026-12-18 on a
# CPU without bf16 (float32, auto), with --ema 0.995 from step 41 on, the raw weights
# scored at every validation up to step 1100 and at every fifth from step 1121 on
# (--raw-every 5: one validation instead of two), --set-lr 2.5e-4 at step 1795. It ran with:
#   RUN_DIR=runs/v8_medium PRESET=medium LR=5e-4 LOSS_BALANCE=none VAL_EVERY=100 PATIENCE=3 \
#     scripts/train_default.sh --k 16 --sigma-range 0.005,0.025 --low-share 0 \
#     --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 \
#     --steps 40000 --ema 0.995 --raw-every 5
# and flattened (best 0.618 at step 1500; 0.622 after step 1600): closed at step 2020, log
# committed to 2020, checkpoint step 1103's (a resume would repeat steps 1104-2020).
# v0.8, second session: v0.1 fine-tuned with the moving average and precise BatchNorm, on
# the v8 data (runs/v9_lite_ft) and on the four samplings with v0.1's noise (0.5-2 %, no
# range noise: runs/v9_lite_ft_v01noise); logs committed, no checkpoints:
#   RUN_DIR=runs/v9_lite_ft PRESET=lite LR=3e-5 LOSS_BALANCE=none VAL_EVERY=100 PATIENCE=3 \
#     INIT_FROM=python/ipfn_fast/weights/default.safetensors scripts/train_default.sh \
#     --sigma-range 0.005,0.025 --low-share 0 --clean-share 0 \
#     --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 --steps 20000 --ema 0.995
#   (runs/v9_lite_ft_v01noise: the same with --sigma-range 0.005,0.02 --range-noise-share 0)
# v0.9: the same fine-tunes with each patch's loss divided by its noise energy
# (LOSS_BALANCE=noise BALANCE_FLOOR=0.005: every level of 0.5-2.5 % weighs the same) and
# --raw-every 0: runs/v10_bal (v0.1's noise on the four samplings), runs/v11_bal_v8 (the v8
# noise, range noise included), logs committed, no checkpoints:
#   RUN_DIR=runs/v10_bal PRESET=lite LR=3e-5 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=100 PATIENCE=3 INIT_FROM=python/ipfn_fast/weights/default.safetensors \
#     scripts/train_default.sh --sigma-range 0.005,0.02 --range-noise-share 0 --low-share 0 \
#     --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 \
#     --steps 20000 --ema 0.995
#   (runs/v11_bal_v8: --sigma-range 0.005,0.025 without --range-noise-share, --raw-every 0)
# and run v12_wide_bal, v0.1 widened to medium with k = 16 on run v10_bal's data and loss
# (flattened at 0.560-0.563, closed at step 510; log only):
#   RUN_DIR=runs/v12_wide_bal PRESET=medium LR=5e-5 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=100 PATIENCE=3 INIT_FROM=python/ipfn_fast/weights/default.safetensors \
#     scripts/train_default.sh --k 16 --widen --sigma-range 0.005,0.02 --range-noise-share 0 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 20000 --ema 0.995 --raw-every 0
# v0.10: run v13_medium_bal, the medium preset with k = 16 from scratch (identity start) on
# the broadened data (four samplings, noise 0.5-2.5 %, range noise) with the balanced loss,
# the moving average and precise BatchNorm; VAL_EVERY=100 to step 213, 200 after (each
# validation cost about 2.5 minutes beside 7 of steps); resumed at step 1201 on 2026-12-21
# (second session: best 0.610 at step 1800, stopped at step 1814, checkpoint committed).
# v0.11: from step 1837 with --set-lr 1.25e-4 and VAL_EVERY=100, in bf16 (auto) on a CPU with
# AVX512-BF16; steps 2329-2845 with --threads 1 beside the shell branch below (best 0.596 at
# step 2700; checkpoint of step 2845 committed). Resume with:
#   RUN_DIR=runs/v13_medium_bal PRESET=medium LR=5e-4 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=100 PATIENCE=3 HOURS=2 scripts/train_default.sh --k 16 --sigma-range 0.005,0.025 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 40000 --ema 0.995 --raw-every 0
# v0.11: run v14_shell, v13 from its step 2329 with a quarter of the clouds thin-walled
# (two sheets 1-5 % of the radius apart, ipfn_fast.sampling.thin_shell), --threads 1 beside
# v13 to step 2846 (log committed, no checkpoint):
#   ... the v13 command ... --threads 1 --shell-share 0.25 --shell-thickness 0.01,0.05
# v0.12: v14_shell is the main line (v13 is left at step 2845): resumed at step 2846 with both
# threads, VAL_EVERY=200 from step 2887 on (a validation costs about 110 s, 200 steps 15
# minutes here). Resume with:
#   RUN_DIR=runs/v14_shell PRESET=medium LR=5e-4 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=200 PATIENCE=3 HOURS=2 scripts/train_default.sh --k 16 --sigma-range 0.005,0.025 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 40000 --ema 0.995 --raw-every 0 --shell-share 0.25 --shell-thickness 0.01,0.05
# v0.13: the thin-walled quarter trades Poisson-disk 2 % for 1 %. v0.1 fine-tuned on run
# v10_bal's data with it (runs/v15_lite_shell: v10_bal's command plus --raw-every 0
# --shell-share 0.25 --shell-thickness 0.01,0.05; runs/v16_lite_shell_r2: the same with a
# temporary option that capped a shell's noise at half its wall,
# docs/results/shell_min_ratio_v013.patch) fell to 0.570-0.610, while v10_bal's command run
# again with today's code (runs/v10_repro, --raw-every 0) gave its 0.563 (logs only). So
# v14_shell went on without the shells as run v17_noshell: v14 resumed from its committed
# step 4068 to step 4483 with the shells, then its checkpoint and log were copied to
# runs/v17_noshell (v14_shell's files stay at step 4068; v17's log holds steps 4061-4480 of
# the shell branch). It validates better (0.576 at step 5400) but is behind v14 on thin-walled
# and CAD shapes (model card v0.13); continued as v18_shell10 below. Resume with:
#   RUN_DIR=runs/v17_noshell PRESET=medium LR=5e-4 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=200 PATIENCE=3 HOURS=2 scripts/train_default.sh --k 16 --sigma-range 0.005,0.025 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 40000 --ema 0.995 --raw-every 0
# v0.14: run v18_shell10, v17_noshell from its committed step 5809 with a tenth of the clouds
# thin-walled (its checkpoint and log copied to runs/v18_shell10; v17's files stay at step
# 5809), in float32 (auto) on a CPU without AVX512-BF16: best 0.567 at step 6800, checkpoint of
# step 7001 committed. Resume with:
#   RUN_DIR=runs/v18_shell10 PRESET=medium LR=5e-4 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=200 PATIENCE=3 HOURS=2 scripts/train_default.sh --k 16 --sigma-range 0.005,0.025 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 40000 --ema 0.995 --raw-every 0 --shell-share 0.1 --shell-thickness 0.01,0.05
# v0.15: the same command resumed from step 7001, bf16 (auto) on an AVX512-BF16 CPU, 1.42 s per
# step; the plateau rule halved the lr to 3.125e-5 at step 7600; best 0.5592 at step 10800
# (v0.1: 0.5634), behind v0.1 on the evaluation meshes (docs/model_card_history.md "v0.15");
# checkpoint of step 11200 committed. Resume with the v0.14 command above.
# v0.16: the same command resumed from step 11200 (best 0.5577 at step 11600, level with v0.1
# on every evaluation: docs/model_card_history.md "v0.16"); checkpoint committed. Resume with
# the v0.14 command above. Beside it, the tangent-plane target against the paper's (logs
# only, docs/results/plane_target_v016.txt), ARM = nearest or plane:
#   RUN_DIR=runs/v19_target_ARM PRESET=lite LR=3e-5 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=100 PATIENCE=3 INIT_FROM=python/ipfn_fast/weights/default.safetensors \
#     scripts/train_default.sh --sigma-range 0.005,0.02 --range-noise-share 0 --low-share 0 \
#     --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 \
#     --steps 300 --ema 0.995 --raw-every 0 --threads 1 --target ARM
#   (runs/v20_scratch_ARM: the same with LR=5e-4, no INIT_FROM, --steps 700)
# v0.17: v18_shell10 resumed from step 14015 to 15844 (best 0.5558 at step 15000, still behind
# v0.1 on the evaluation meshes; checkpoint committed; resume with the v0.14 command above),
# and run v21_lite_k24, v0.1 warm-started at k = 24 (log only, flattened at 0.570):
#   RUN_DIR=runs/v21_lite_k24 PRESET=lite LR=5e-5 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=200 PATIENCE=3 HOURS=2.3 INIT_FROM=python/ipfn_fast/weights/default.safetensors \
#     scripts/train_default.sh --k 24 --sigma-range 0.005,0.02 --range-noise-share 0 \
#     --low-share 0 --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 \
#     --seed 7 --steps 20000 --ema 0.995 --raw-every 0
# v0.21: the patch frame (ModelConfig.frame = "pca": every patch turned into its principal
# frame, normal along z, before the network sees it, and the output turned back). Run v22_pca,
# v0.1 fine-tuned in that frame (log only):
#   RUN_DIR=runs/v22_pca PRESET=lite LR=5e-5 LOSS_BALANCE=noise BALANCE_FLOOR=0.005 \
#     VAL_EVERY=100 PATIENCE=3 INIT_FROM=python/ipfn_fast/weights/default.safetensors \
#     scripts/train_default.sh --sigma-range 0.005,0.02 --range-noise-share 0 --low-share 0 \
#     --clean-share 0 --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 \
#     --steps 20000 --ema 0.995 --raw-every 0 --frame pca
# and an A/B from scratch on v0.1's recipe (Poisson-disk only, noise 0.5-2 %, the paper's
# loss) with the moving average, side by side at one thread each, ARM = none, pca or
# pca_spin (FRAME = "none", "pca", "pca --frame-spin"; logs only):
#   RUN_DIR=runs/v23_scratch_ARM PRESET=lite PATCH_RADIUS=none LR=5e-4 LOSS_BALANCE=none \
#     VAL_EVERY=100 PATIENCE=3 HOURS=1.75 scripts/train_default.sh --samplings poisson \
#     --sigma-range 0.005,0.02 --range-noise-share 0 --low-share 0 --clean-share 0 \
#     --val-settings poisson:0.01,poisson:0.02,scanline:0.015 --seed 7 --steps 2900 \
#     --ema 0.995 --raw-every 0 --threads 1 --frame FRAME
# v23_scratch_none then went on from step 2900 with both threads: the same command without
# --threads 1, with --steps 8000 HOURS=0.85 and --set-lr 2.5e-4.
# v0.22, noise conditioning (--noise-input: every module also sees the cloud's estimated
# noise, read on each training cloud as denoise reads it). From scratch, the v23 command
# with --noise-input (the same data stream; compared with v23_scratch_none's log):
#   RUN_DIR=runs/v24_noise_scratch ... (the v23 command) ... --threads 1 --frame none --noise-input
# then from step 2900 with --steps 8000 --set-lr 2.5e-4 (v23's schedule), stopped at 4740.
# The same on v0.1's 27 meshes (checkpoint committed; resume with --steps 8000, without
# --set-lr: the run is at 2.5e-4):
#   RUN_DIR=runs/v26_noise_scratch27 VAL_EVERY=200 ... (the v24 command) ... --exclude \
#     "$EVAL_MESHES",alligator.obj,beetle.obj,cheburashka.obj,homer.obj,woody.obj,ogre.obj,nefertiti.obj
# (spell EVAL_MESHES out: --exclude replaces the script's). v0.1 fine-tuned with the
# conditioning added (its maps start at zero): runs/v25a (LR=1e-4, --sigma-range
# 0.005,0.025), v25 (LR=3e-5 --noise-lr-factor 30) and v25b (the same on 27 meshes), with
#   INIT_FROM=python/ipfn_fast/weights/default.safetensors ... --noise-input (logs only).
# v0.23: v26 resumed from step 4014 (stopped at 4345, resumed) to 6000 as the control, and
# v27_noise_inflate forked from v26's step-4345 checkpoint (its best_val reset, so that its
# best_weights are its own) with the readings told inflated on half the training clouds
# (the estimate over-reads CAD shapes' pockets and edges), side by side at one thread each:
#   RUN_DIR=runs/v27_noise_inflate ... (the v26 command) ... --steps 6000 --noise-inflate 0.5,3 \
#     --export runs/v27_noise_inflate/final_weights.safetensors
# then v27 from step 6000 with --steps 8000, and beside it v28_noise_inflate_strong, forked
# from v27's step-6175 checkpoint (best_val reset) with --noise-inflate 0.75,4 (checkpoint of
# step 8000 committed in v0.23; resume with RUN_DIR=runs/v28_noise_inflate_strong,
# --noise-inflate 0.75,4, a higher --steps and the export path changed to its own folder).
# v0.24 resumed v28 alone at one thread (HOURS=2.5) with --steps 12000, then --steps 14000
# (stopped at step 12254 for the evaluations; that checkpoint is committed).
# v0.25 took v28 on to step 12666 (lr halved to 6.25e-5 at 12400; log committed, its
# checkpoint not: step 12254's stays) and exported it (runs/v28_noise_inflate_strong/
# final_weights.safetensors, committed), then started v29_self_pass from those weights: a
# quarter of every batch cut from the network's own output (--self-pass 0.25: a second pass
# learnt on what the first leaves), scored on two passes (--val-passes 2):
#   RUN_DIR=runs/v29_self_pass INIT_FROM=runs/v28_noise_inflate_strong/final_weights.safetensors \
#     PRESET=lite PATCH_RADIUS=none LR=1e-4 LOSS_BALANCE=none VAL_EVERY=200 PATIENCE=3 \
#     scripts/train_default.sh (the v28 flags) --steps 40000 --self-pass 0.25 --val-passes 2 \
#     --export runs/v29_self_pass/final_weights.safetensors
# (resume: the same command; INIT_FROM is ignored once the run folder has a checkpoint).
# It ran at one thread with HOURS=2.4, stopped at step 3652 (best 0.5108 at 3600, lr 5e-5
# since 1600); that checkpoint is committed.
# v0.26 resumed it (the same command, HOURS=2.1) to step 5305, where it had flattened (best
# still 0.5108 at 3600; lr 1.25e-5 since 5200); its checkpoint stays step 3652's (a
# flattened run is not resumed); step 3600's weights are committed as
# runs/v29_self_pass/step3600_weights.safetensors (the candidate default evaluated in
# v0.26, not shipped: behind v0.1 at 100K points).
# v0.26's fix probe, v30_dense: those weights fine-tuned with 100K-point clouds in the bank
# (stopped at step 1200, export committed; checkpoint not):
#   RUN_DIR=runs/v30_dense INIT_FROM=runs/v29_self_pass/step3600_weights.safetensors \
#     LR=5e-5 HOURS=1.0 ... (the v29 command) ... --seed 8 --resolutions 10000,50000,100000 \
#     --export runs/v30_dense/final_weights.safetensors
# v0.27 shipped that export as the `default` (python/ipfn_fast/weights/default.safetensors;
# its JSON holds the lineage). To train on from it, start a run from the export
# (INIT_FROM=runs/v30_dense/final_weights.safetensors) with the same flags, e.g. with
# --resolutions 10000,30000,50000,100000; keep --seed 8 so the validation clouds stay.
# A resumed run takes its train config from this command line, not from the checkpoint:
# keep LOSS_BALANCE and BALANCE_FLOOR as the run started (noise, 0.005 for runs/v3).
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-../shared/data/meshes}
EVAL_MESHES="fertility.obj,m355.off,cycloidal.ply,chair_model.obj,ADIS16480.STL,busted.STL"
VAL_MESHES="$DATA/m60.off $DATA/trim-star.obj"
exec python3 -m ipfn_fast.train \
  --meshes "$DATA" --exclude "$EVAL_MESHES" --val $VAL_MESHES \
  --out "${RUN_DIR:-runs/v3}" --preset "${PRESET:-lite}" --patch-radius "${PATCH_RADIUS:-none}" \
  ${INIT_FROM:+--init-from "$INIT_FROM"} \
  --patch-size 1000 --batch-size "${BATCH:-8}" --lr "${LR:-1e-4}" --patience "${PATIENCE:-3}" \
  --precision "${PRECISION:-auto}" --val-every "${VAL_EVERY:-100}" --hours "${HOURS:-2.5}" \
  --loss-balance "${LOSS_BALANCE:-noise}" --balance-floor "${BALANCE_FLOOR:-0.005}" \
  --no-progress "$@"
