# The paper's MT9 split at a CPU-feasible scale (35.5 minutes on 2 cores from an empty folder, 3 seeds, on 2026-12-22;
# 39.4 on 2026-12-18 with pseudo-labels; 39.0 without them; 51.5 and 62.3 minutes on 2026-12-17 before the flow gap):
# per task 30 episodes of which 10 action-labeled, 64x64 frames, small presets,
# 25 seeded evaluation rollouts per task for SOF and BC, 3 training seeds for the skill policy,
# Flow2Action and BC (one shared tokenizer); eval/results.md has mean +- SE over seeds beside the paper.
# Measured on 2026-12-17 (issue 15), 3 seeds, 25 rollouts per task (the paper: SOF 0.69 vs BC 0.57):
#   without causal_decode / plan_steps: SOF 0.61 +- 0.02 (0.65 / 0.61 / 0.57) vs BC 0.74 +- 0.02 (0.77 / 0.74 / 0.71);
#   with them (this file):              SOF 0.70 +- 0.01 (0.70 / 0.71 / 0.68), same BC.
# Why: the offline decomposition showed the 8 executed actions depending on the plan's last codes (Flow2Action
# read all 32 plan steps; the decoder attended to every code), which the skill policy predicts worst. With a
# causal decoder and Flow2Action reading the first 8 steps, the executed actions depend on codes 0-1 only.
# Measured and not adopted (seed 0, SOF 0.65 / BC 0.77 without them): random-shift augmentation (policy shift 2:
# SOF 0.52; BC shift 2: 0.54), plan_steps 16 without causal_decode (0.69; seed 1 0.67 vs 0.61), plan_steps 8
# alone (0.67).
# Measured on this file's chain and not adopted (2026-12-17, same split; greedy 0.70 / 0.71 / 0.68 per seed):
# evaluate samples 16 with topk decoding (0.69 / 0.68, seeds 0-1, though it halves the offline executed error),
# train-policy steps 3000 (0.72 / 0.69), policy image_size 64 (0.66, seed 0; BC at 64: 0.68 vs 0.77),
# execute_steps 4 (0.72 / 0.73 / 0.67; BC 0.76 vs 0.77, seed 0). Paired sign tests vs this file: SOF p >= 0.20
# each (none significant); BC at 64 px is worse (p = 0.001). Also worse: topk decoding (0.65 / 0.67) and
# Flow2Action frame_size 32 (0.70 / 0.65).
# Measured on this file's chain and not adopted (later the same day), only the skill policy's videos changed:
# 50 action-free videos per task (the paper's number; 40 unlabeled + the same 10 labeled, same tokenizer and
# Flow2Action): 0.67 / 0.68 / 0.65 on 3 seeds, pooled paired sign test p = 0.02 (worse), though its token accuracy
# rose (0.34 vs 0.30); the 20 unlabeled videos replaced by videos with noise on the expert's actions
# (metaworld action_noise 0.3, DART-style): 0.64 (seed 0, p = 0.03; token accuracy 0.17).
# evaluate temporal_ensemble: true with execute_steps: 4 (ACT's temporal ensembling, both policies), on that
# chain: SOF 0.747 / 0.764 / 0.738 (paired p 0.09 / 0.07 / 0.05), BC 0.769 / 0.813 / 0.782 (p 1.0 / 0.005 / 0.001).
# On since 2026-12-17 (evening). A fresh run of this file from an empty folder took 51.5 minutes (3090 s; evaluate
# 927 s) on 2 cores: SOF 0.71 +- 0.02 (0.73 / 0.67 / 0.72) vs BC 0.75 +- 0.02 (0.75 / 0.70 / 0.78). The same
# chain without temporal_ensemble (execute_steps 8): SOF 0.69 +- 0.02 (0.73 / 0.69 / 0.65), BC 0.72 +- 0.03
# (0.73 / 0.66 / 0.75). Pooled paired sign tests, with vs without: SOF 50 wins / 40 losses (p = 0.34), BC 37 / 17
# (p = 0.009). BC gets the better recipe, so SOF is compared with it. The fresh chain differs from the one above
# (training is not bit-reproducible across thread counts and machines), so seed figures move by a few points.
# 2026-12-17 (late): the same file from an empty folder again reproduced those figures seed for seed (SOF 0.73 / 0.67
# / 0.72, BC 0.75 / 0.70 / 0.78; tokenizer val L1 0.00478 px, 52.6% of the codes) but took 62.3 minutes (3739 s:
# ingest 227, tokenizer 843, policy 627, Flow2Action 412, BC 470, evaluate 1122 s) on a slower day of this machine.
# On that chain, Flow2Action trained on the skill policy's own plans (train-flow2action inputs: policy: the plan
# decoded from the policy's greedy tokens at each labeled segment's first frame, exactly what it reads in closed
# loop) instead of the tokenizer's reconstructions: SOF 0.74 +- 0.00 (0.73 / 0.75 / 0.74) vs 0.71 +- 0.02, pooled
# paired sign test 70 wins / 46 losses, p = 0.03 (better; bin-picking 0.15 -> 0.35, faucet-close 0.68 -> 0.89,
# box-close 0.51 -> 0.36). BC 0.75 +- 0.02 on the same chain: SOF is 0.01 behind. On since then (this file). On the
# demo data it did not help (0.81 vs 0.84, above), so the demo keeps recon.
# Measured on that chain and not adopted (2026-12-18): Flow2Action pool: spatial_softmax (BC's pooling): SOF 0.75 /
# 0.73 / 0.75 vs 0.73 / 0.75 / 0.74, pooled paired sign test 35 wins / 34 losses.
# train-flow2action steps 3000: SOF 0.77 / 0.76 / 0.66 (seed 2: 7 wins / 26 losses, p = 0.001), pooled 37 / 45;
# its validation MSE fell 5% (0.0426 / 0.0447 vs 0.0451 / 0.0469) but the rollouts did not follow.
# 2026-12-18: flow over frames 0.05 s apart (flow gap_seconds: 0.05; 4 frames at MetaWorld's 80 Hz, 1 at LIBERO's
# 20 Hz) instead of consecutive frames, the chain after flow retrained, on this file's chain otherwise (BC unchanged):
#   gap 1 (before): SOF 0.74 +- 0.00 (0.73 / 0.75 / 0.74); tokenizer val L1 0.00478 vs mean-flow 0.00682 px (0.70x)
#   gap 4 (on):     SOF 0.77 +- 0.01 (0.75 / 0.78 / 0.77), pooled paired sign test vs gap 1: 54 wins / 37 losses
#                   (p = 0.09); tokenizer 0.00977 vs 0.0216 px (0.45x), 45.5% of the codes; skill-policy token
#                   accuracy 0.35 / 0.36 / 0.34 (was 0.27 / 0.27 / 0.28); Flow2Action val MSE 0.042 / 0.038 / 0.037
#                   (was 0.045 / 0.047 / 0.045). BC on the same store and labeled episodes: 0.75 +- 0.02.
#   gap 2 (0.025 s): SOF 0.73 +- 0.01 (0.74 / 0.71 / 0.75), worse than gap 4 (59 / 37, p = 0.03); tokenizer 0.57x.
#   gap 8 (0.1 s):  SOF 0.70 +- 0.02 (0.68 / 0.75 / 0.67), worse than gap 4 (84 / 38, p < 0.001).
# At 64 px the moving pixels' flow (p50) is 0.11 px at gap 1, below DIS's measured noise floor (0.16-0.17 px); 0.47 px
# at gap 4 (81% of moving pixels above the floor, was 32%).
# Measured on the gap-4 chain and not adopted (2026-12-18; SOF 0.747 / 0.778 / 0.773 per seed on it, pooled paired
# sign tests over the same init states):
#   train-tokenizer moving_weight 1 (chain after flow retrained): SOF 0.724 / 0.813 / 0.729, 47 wins / 54 losses
#   (p = 0.55); tokenizer val L1 0.0113 px = 0.52x the mean-flow baseline (over the bar's 0.5x), token accuracy 0.36 /
#   0.37 / 0.36 but Flow2Action val MSE 0.046 / 0.043 / 0.050.
#   train-flow2action plan_steps 12: 0.733 / 0.724 / 0.720, 29 / 56 (p = 0.005, worse).
#   train-flow2action frame_size 32 with pool spatial_softmax (BC's image size and pooling): 0.733 / 0.756 / 0.782,
#   42 / 48 (p = 0.60).
#   evaluate execute_steps 2 (temporal ensemble replanning every 2 steps, both policies; seeds 0-1): SOF 0.747 /
#   0.764, 13 / 16 (p = 0.71); BC 0.751 / 0.733 vs 0.751 / 0.702, 13 / 6 (p = 0.17).
# 2026-12-18: this file from an empty folder (fresh clone of 15ff032, nothing else on the machine) took 39.0 minutes
# (2339 s: ingest 152, flow 8, tokenizer 559, tokenize 16, policy 387, Flow2Action 212, BC 290, evaluate 710 s):
# SOF 0.75 +- 0.01 (0.74 / 0.75 / 0.77) vs BC 0.75 +- 0.02 (0.75 / 0.70 / 0.78), pooled paired sign test 56 wins / 51
# losses (p = 0.70). Tokenizer and skill policy reproduced the gap-4 chain's bit for bit; Flow2Action did not (that
# chain's training plans were decoded whole, these only for the 8 steps read: equal to float16 rounding), and SOF
# moved from 0.77 to 0.75 (26 / 35 against it, p = 0.31): the spread of one retraining.
# Measured on that fresh chain and not adopted (2026-12-18, later; pooled paired sign tests against its SOF):
#   50 videos per task (the paper's number; the same 10 labeled; everything after ingest retrained): SOF 0.716 / 0.738
#   / 0.733, 42 / 58 (p = 0.13); policy token accuracy 0.38 / 0.38 / 0.36 (was 0.35 / 0.36 / 0.34).
#   50 videos and train-policy steps 3000: SOF 0.680 / 0.720 / 0.827, 53 / 60 (p = 0.57); token accuracy 0.42 / 0.41 /
#   0.41, Flow2Action val MSE 0.036 / 0.035 / 0.032 (was 0.043 / 0.037 / 0.038).
#   train-policy lead_tokens 2 with tail_weight 0.25 (the 2 codes the executed steps depend on weigh 4x the other 6):
#   SOF 0.764 / 0.693 / 0.778, 46 / 51 (p = 0.69); held-out greedy accuracy of the first token 0.46 (was 0.40).
#   For scale: the same policy and Flow2Action retrained by the same code with one torch thread: SOF 0.707 / 0.707 /
#   0.778, 36 / 51 (p = 0.13), offline figures within 0.01. Against it the three above: 55 / 56, 62 / 54, 64 / 54.
# This file with seeds [0, 1, 2, 3, 4] (seeds 3-4 added to the fresh chain): SOF 0.74 +- 0.01 (0.742 / 0.747 / 0.769 /
# 0.716 / 0.720) vs BC 0.74 +- 0.01 (0.751 / 0.702 / 0.782 / 0.751 / 0.729), pooled paired sign test 97 / 102 (p = 0.78).
# Measured on that fresh chain and not adopted (2026-12-18, evening):
#   train-tokenizer codebook 256 (240 codes, 80% used; val L1 0.48x the mean-flow baseline; token accuracy 0.40-0.42):
#   SOF 0.76 +- 0.02 over 5 seeds (0.751 / 0.738 / 0.804 / 0.720 / 0.787), 99 / 75 against this file (p = 0.08),
#   110 / 91 against BC (p = 0.20): 0.02 over BC, not significant, so this file keeps 1000 codes.
#   train-tokenizer codebook 64 (all 64 used, 0.48x): SOF 0.76 +- 0.02 (0.733 / 0.751 / 0.787), 47 / 44 (p = 0.83).
#   train-tokenizer resolution 32: SOF 0.71 +- 0.03 (0.729 / 0.738 / 0.653), 44 / 75 (p = 0.006, worse); token
#   accuracy 0.28; the tokenizer took 2.0x as long.
# Failure modes (eval results.md; seed 0 of the fresh chain): 14 of SOF's 58 failed rollouts ended stuck (hand within
# 1 cm over the last 100 steps), 34 of BC's 56; SOF's failures wander (all 20 on assembly). Consecutive plans' mean
# |action| difference on their 4 shared steps (6 tasks): SOF 0.154 in successes vs 0.238 in failures, BC 0.131 vs 0.221.
# Measured on that fresh chain and not adopted (2026-12-18, late; 3 seeds, pooled paired sign tests against its SOF):
#   train-policy vision_width 32: SOF 0.756 / 0.711 / 0.769, 40 / 45 (p = 0.67); token accuracy 0.35-0.37.
#   train-policy dim 256, layers 4: SOF 0.724 / 0.751 / 0.764, 42 / 46 (p = 0.75); token accuracy 0.35-0.40.
#   codebook 256 with train-policy dim 256, layers 4: SOF 0.769 / 0.729 / 0.791, 55 / 48 (p = 0.56), 56 / 57 against
#   codebook 256 alone; token accuracy 0.43-0.44, Flow2Action val MSE 0.035-0.040.
#   train-flow2action use_frame false (the plan alone): SOF 0.720 / 0.778 / 0.742, 41 / 45 (p = 0.75).
# Oracle (evaluate --policy oracle: the scripted expert's own tokens, seed 0): 0.54 of 90 rollouts with this file's
# Flow2Action (SOF 0.72 on them, p = 0.002); 0.76 of 45 with a Flow2Action trained on recon, equal to SOF there (34 / 34).
# 2026-12-18 (night), on that fresh chain, 5 seeds, pooled paired sign tests over the same init states:
#   train-flow2action pseudo_label: true (a labeler, Flow2Action on the store's flow of the labeled training
#   episodes, val MSE 0.020 vs 0.043 on the policy's plans, labels the 20 action-free episodes per task; Flow2Action
#   trains on both): SOF 0.77 +- 0.02 (0.716 / 0.769 / 0.804 / 0.764 / 0.804) vs 0.74, 100 / 63 (p = 0.005);
#   against BC 123 / 91 (p = 0.03); assembly 0.21 -> 0.42, door-open 0.85 -> 0.98. On since then (this file).
#   With codebook 256 as well: 0.75 +- 0.02, 109 / 115 against codebook 256 alone (p = 0.74): they do not stack.
#   BC on the same pseudo-labels (train-bc --pseudo-labeler RUNS/flow2action/seed-K/labeler; VPT's recipe, not the
#   paper's baseline, so not in this file's table): 0.81 +- 0.02 (0.836 / 0.804 / 0.782, seeds 0-2), 83 / 41 vs
#   BC (p < 0.001) and 71 / 41 vs SOF with pseudo-labels (p = 0.006).
# This file from an empty folder (fresh clone of c03b715; 2026-12-18, night): 39.4 minutes (2361 s: ingest 167, flow 8,
# tokenizer 506, tokenize 13, policy 340, Flow2Action 441, BC 250, evaluate 634 s; a test ran beside it for ~5 min):
# SOF 0.76 +- 0.02 (0.747 / 0.742 / 0.791) vs BC 0.75 +- 0.02 (0.751 / 0.702 / 0.782, the same as before bit for bit),
# paired 66 / 56 (p = 0.42). Its skill policy retrained differently (token accuracy within 0.004), so this is a
# second replicate of seeds 0-2: against the fresh chain's SOF without pseudo-labels 49 / 44 (p = 0.68). The gain of
# the 5-seed test above came mostly from seeds 3-4 (0.764 / 0.804 vs 0.716 / 0.720).
# 2026-12-21: this file from an empty folder again (a test suite ran beside it for its first 12 minutes: 64.6 minutes,
# tokenizer 1322 s instead of 506): SOF 0.747 / 0.742 / 0.791 and BC 0.751 / 0.702 / 0.782, the 2026-12-18 run's
# figures seed for seed (paired 66 / 56, p = 0.42). On that chain (pooled paired sign tests, same init states):
#   BC with pseudo-labels as an ablation row (ablations: [{name: bc-pseudo-label, policy: bc, set:
#   [train-bc.pseudo_label=true]}]; VPT's recipe, the labelers of train-flow2action; 597 s more): 0.79 +- 0.01
#   (0.813 / 0.773 / 0.773), 68 / 40 vs BC (p = 0.009), 59 / 41 vs SOF (p = 0.09). Not on by default (time budget).
#   train-flow2action frame_size 32 with pool spatial_softmax (BC's view of the frame), with pseudo_label, 5 seeds
#   (seeds 3-4 added to the chain): SOF 0.78 +- 0.01 (0.756 / 0.800 / 0.796 / 0.747 / 0.778) vs 0.76 +- 0.01
#   (0.747 / 0.742 / 0.791 / 0.738 / 0.782), 78 / 61 (p = 0.18); val MSE lower on all 5 seeds (0.034-0.044 vs
#   0.037-0.048); seeds 0-2 against BC 75 / 49 (p = 0.02), against BC with pseudo-labels 54 / 52. Not adopted.
# 2026-12-21 (later), on that chain, 3 seeds, pooled paired sign tests against its SOF (0.747 / 0.742 / 0.791), none adopted:
#   train-flow2action task_embedding learned (the task beside the plan, as BC reads it; not the paper's): 0.773 /
#   0.733 / 0.738, 34 / 42 (p = 0.42), val MSE unchanged (0.042 / 0.038 / 0.038); with frame_size 32 and pool
#   spatial_softmax: 0.751 / 0.756 / 0.791, 43 / 39 (p = 0.74).
#   train-tokenizer horizon 16, downsample 2 (a token per 2 flow steps; the executed steps read 4 codes):
#   0.747 / 0.733 / 0.800, 45 / 45; token accuracy 0.28 (was 0.35); tokenizer 0.52x its mean-flow baseline.
#   train-flow2action frame_size 32, pool spatial_softmax, steps 3000 (labeler val MSE 0.014-0.015): 0.760 / 0.778 /
#   0.782, 53 / 44 (p = 0.42), though its val MSE fell to 0.036 / 0.029 / 0.031.
#   Val MSE per link on Flow2Action's validation episodes (seed 0): store flow 0.0195 (the labeler), the tokenizer's
#   reconstruction 0.0265, the policy's plans 0.043 (this file's Flow2Action), BC 0.047: the skill policy loses most.
#   BC with pseudo-labels from those 3000-step labelers (train-bc.pseudo_label): 0.82 +- 0.01 (0.809 / 0.804 / 0.849),
#   44 / 21 vs the 1500-step labelers' (p = 0.006), 59 / 27 vs SOF with the same labelers (p < 0.001); its val MSE
#   (0.037 / 0.030 / 0.031) equals that Flow2Action's.
# 2026-12-22, on that chain (its tokenizer and skill policy; Flow2Action retrained), 3 seeds, pooled paired sign tests:
#   decoding: expected in train-flow2action and evaluate (the plan of each token's expected code, the probability-
#   weighted mean of the FSQ grid points, along the greedy sequence; Flow2Action trains on those plans): SOF 0.81 +-
#   0.01 (0.787 / 0.813 / 0.831), 56 / 22 vs greedy (p < 0.001), 84 / 40 vs BC (p < 0.001), 61 / 45 vs BC with
#   pseudo-labels (p = 0.15); Flow2Action val MSE 0.037 / 0.028 / 0.032 (was 0.043 / 0.037 / 0.038). On since then.
#   With it, train-policy plan_weight 10, plan_steps 8 (an L1 plan loss through the frozen decoder; the policy and
#   Flow2Action retrained): 0.76 +- 0.01 (0.76 / 0.75 / 0.77), 16 / 50 vs expected alone (p < 0.001, worse).
# 2026-12-22: this file from an empty folder (fresh clone of 1bf3f7c): 35.5 minutes (2132 s: ingest 143, flow 8,
# tokenizer 420, tokenize 13, policy 320, Flow2Action 416, BC 242, evaluate 567 s): SOF 0.81 +- 0.01 (0.787 / 0.813 /
# 0.831) vs BC 0.75 +- 0.02 (0.751 / 0.702 / 0.782), paired 84 / 40 (p < 0.001), the rollouts above one for one.
# With seeds [0, 1, 2, 3, 4] (seeds 3-4 added, 17.5 minutes more): SOF 0.80 +- 0.01 (0.787 / 0.813 / 0.831 / 0.756 /
# 0.791) vs BC 0.75 +- 0.01 (0.751 / 0.702 / 0.782 / 0.769 / 0.742), paired 128 / 76 (p < 0.001): +0.047 over 5 seeds.
name: metaworld-mt9-cpu
description: SOF vs BC on the 9 MetaWorld tasks at CPU scale
store: data/metaworld-mt9-cpu.zarr
runs: runs/metaworld-mt9-cpu
# Two processes for ingest and the rollouts (same results as one; the 57 minutes above were measured with one).
workers: 2
seeds: [0, 1, 2]
sources:
  - kind: metaworld
    options:
      tasks: [door-open, door-close, bin-picking, box-close, drawer-open, faucet-close, faucet-open, handle-press, assembly]
      episodes: 30
      labeled: 10
      size: 64
      camera: corner
# Measured on the demo data (issue 15, 20 rollouts/task): Flow2Action trained on the tokenizer's
# reconstructions (inputs: recon) and greedy skill decoding took SOF from 0.47 to 0.75-0.80 (BC 0.85);
# flow over frames 0.1 s apart (flow.gap_seconds: 0.1) raised the flow signal but not the success rate.
# Also measured on the demo data (F2A 1200 steps, 3 F2A seeds x 60 rollouts unless noted), none beat the
# defaults (SOF 0.84 +- 0.03, BC 0.86 +- 0.03): execute_steps 4 (SOF 0.83, BC 0.87), beam decoding (0.78,
# 1 seed), gap-8 flow with F2A 1200 (0.68, 1 seed), train-flow2action inputs: policy (0.81), frame_size: 32
# (0.80, 2 seeds).
stages:
  flow: {estimator: dis, preset: medium, gap_seconds: 0.05}
  train-tokenizer: {preset: tiny, steps: 1500, causal_decode: true}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1500}
  train-flow2action: {preset: tiny, steps: 1500, inputs: policy, plan_steps: 8, pseudo_label: true, decoding: expected}
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: metaworld, policies: [sof, bc], episodes: 25, size: 64, max_steps: 500, videos: 1, decoding: expected,
             temporal_ensemble: true, execute_steps: 4}
