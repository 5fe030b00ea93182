# dad_ros train: default options, generated from dad_ros/train/config.py (TrainConfig)
# by `make params`: edit the field there, then regenerate.
# Use with `dad_ros train --config params/train.yaml ...`; every key is also a flag
# (--key-name), and flags win. Empty lists/null mean "not set".


# --- data
# rosbag2 folder(s) or files of training traversals
bags: []
# WildCross-layout sequence folder(s) of training traversals
sequences: []
# held-out bag(s) used as validation queries
val_bags: []
# held-out sequence folder(s) used as validation queries
val_sequences: []
# without explicit validation inputs: 'last' holds out the last training traversal (when there are
# two or more), 'none' skips validation (last|none)
val_holdout: last
# RGB image topic in bags (default: auto-detect)
rgb_topic: null
# depth image topic in bags (default: auto-detect)
depth_topic: null
# pose/odometry topic in bags (default: auto-detect)
pose_topic: null
# use every n-th frame of each traversal
frame_every: 1
# validation: a retrieval within this many metres is correct (WildCross: 25)
val_threshold: 25.0

# --- model
# base SALAD checkpoint (official flat layout), or a model preset name (e.g. tiny) for a seeded
# random base
base: ''
# seed of the random base when --base is a preset name
base_seed: 0
# what to train: 'dad' (F_d and alpha), 'rgb-finetune' (RGB patch embedding only, triplet loss, no
# depth) or 'salad' (WildCross's SALAD recipe: last blocks + aggregator, multi-similarity loss)
# (dad|rgb-finetune|salad)
mode: dad
# trainable last ViT blocks in 'salad' mode (a preset base trains every parameter)
salad_blocks: 2
# initialisation of F_d: rgb_sum, zero or random (rgb_sum|zero|random)
depth_init: rgb_sum

# --- preprocessing
# network input size H [W] (default: 224 for 'salad' as WildCross trains SALAD, else 322)
image_size: null
# 'tensor' resizes the normalised float image (WildCross evaluation), 'pil' the uint8 image with
# Pillow (SALAD's own eval) (pil|tensor)
resize: tensor
# depth clip and scale in metres
max_depth: 60.0
# depth scaling: 'metric' (d / max_depth), 'inverted' (1 - d / max_depth: near is large, invalid
# stays 0) or 'relative' (per-image min-max) (metric|inverted|relative)
depth_norm: metric

# --- depth source
# DAD's depth: 'sensor' (the bags' depth topic, the sequences' depth files) or 'dav2' (Depth
# Anything V2 on the RGB frames, computed once and cached; the data needs no depth) (sensor|dav2)
depth_source: sensor
# Depth Anything V2 weights (.pth) for --depth-source dav2
depth_checkpoint: ''
# relative or metric DAv2 head (default: from the file name) (relative|metric)
depth_kind: null
# metric DAv2 output range in metres (default: from the file name: hypersim 20, vkitti 80)
depth_max_m: null
# short side of the DAv2 input (the authors use 518)
depth_input_size: 518
# DAv2 precision: fp32 (reference), bf16 or fp16 autocast (about 2e-2 relative error; fp16 only
# where the device has fast fp16) or auto (bf16 on CPUs with AVX-512 BF16 or AMX and GPUs with
# bf16, else fp32) (fp32|bf16|fp16|auto)
depth_precision: fp32

# --- tuples
# positives lie within this many metres
positive_radius: 5.0
# and travel within this many degrees of the anchor's direction
positive_heading_deg: 10.0
# negatives lie farther than this many metres
negative_radius: 50.0
# frames this close (metres) are not positives (WildCross: 0, i.e. the anchor itself and coincident
# frames)
exclude_radius: 0.0
# frames of the same traversal within this many seconds of the anchor are not positives (0: off)
exclude_adjacent_s: 0.0
# use every n-th frame of a traversal as an anchor (WildCross SALAD: 5)
anchor_every: 1
# anchors need this many positives (default: 4 for 'salad' places, else 1)
min_positives: null

# --- loss
# triplet margin
margin: 0.1
# triplet distance on L2-normalised descriptors (euclidean|cosine)
distance: euclidean
# weight of the alignment term 1 - cos(z_s, z_t) ('dad')
lambda_align: 0.05
# hard negatives per anchor and step
negatives: 1
# hard negatives are drawn from this many most similar true negatives (mined in descriptor space
# each epoch)
negative_pool: 10
# multi-similarity alpha ('salad')
ms_alpha: 1.0
# multi-similarity beta ('salad')
ms_beta: 50.0
# multi-similarity base ('salad')
ms_base: 0.0
# multi-similarity miner epsilon ('salad')
miner_epsilon: 0.1
# places per batch ('salad')
places_per_batch: 128
# images per place ('salad')
views: 4

# --- training
# anchors per step ('dad', 'rgb-finetune')
batch_size: 16
# training epochs
epochs: 10
# AdamW learning rate
lr: 0.0001
# learning rate of alpha ('dad'; default: --lr)
alpha_lr: null
# learning rate of F_d ('dad'; default: --lr; its effect on the tokens is scaled by alpha)
depth_lr: null
# AdamW weight decay
weight_decay: 0.0001
# linear learning-rate warm-up, in epochs
warmup_epochs: 1.0
# epochs after which the learning rate is multiplied by --gamma (WildCross SALAD: 10 20)
milestones: []
# learning-rate decay factor at each milestone
gamma: 0.1
# compute the teacher descriptors once per frame and reuse them (off: recompute every step, for
# benchmarking only)
teacher_cache: true
# seed of sampling, mining and initialisation
seed: 0
# strength (0-1) of random photometric augmentation of the training steps' RGB: exposure, colour
# cast, gamma, contrast, saturation, haze, noise, and a small zoom/shift (depth and validation
# untouched; 0: off)
augment: 0.0

# --- runtime
# cpu, cuda, cuda:N or auto
device: auto
# number format of the forward passes: fp32, bf16 (frozen weights and the teacher cache in bf16;
# trained weights, optimiser, losses and normalisations fp32), fp16 (devices with fast fp16,
# loss-scaled) or auto (bf16 on CPUs with AVX-512 BF16 or AMX and GPUs with bf16, else fp32)
# (fp32|bf16|fp16|auto)
precision: auto
# recompute ViT blocks in the backward pass on GPU to save memory
grad_checkpointing: true
# images per forward pass when embedding all frames
embed_batch_size: 32
# torch CPU threads (0: leave the default)
threads: 0
# folder of the frame, depth and teacher caches (default: RUN_DIR/cache); entries are
# content-addressed and built under a lock, so concurrent runs on the same data may share one
cache_dir: ''
# write a step line to log.jsonl every n steps
log_every: 1
