"""The paper's full setting: 640x192, batch 4 (Monodepth2's default), Adam 1e-4, 2000 samples/epoch, <= 1800 epochs.

Every config starts from this one (``cpu_small``, ``smoke`` and users' files change a few
fields of it): its keys and their types are the schema that :func:`raumvo_jax.configs.load`
checks (``raumvo_jax/configs/_schema.py`` holds the allowed values). Sizes are pixels
(``image_size`` is (W, H) of the network input), depths metres.
"""

from ml_collections import ConfigDict


def get_config() -> ConfigDict:
    return ConfigDict({
        "name": "paper",
        "seed": 0,
        "data": {
            "image_size": [640, 192],          # network input (W, H)
            "train_sequences": ["00", "01", "02", "03", "04", "05", "06", "07", "08"],
            "test_sequences": ["09", "10"],
            "matches": None,                   # None: ROOT/matches (the match cache's default)
            "matcher": None,                   # None: any matcher's caches; a name: others' are refused
            "match_threshold": 0.9,            # SuperGlue confidence kept for F2F
            "max_matches": 512,                # matches per pair, padded with weight 0
            "augment": True,                   # Monodepth2 colour jitter
            "flip": True,                      # horizontal flip (p = 0.5)
            "stride": 1,
            "min_matched_fraction": 0.5,       # phase 2 refused when fewer of the cached pairs have
                                               # f2f.min_matches confident matches (0: never refused)
        },
        "model": {
            "min_depth": 0.1,
            "max_depth": 100.0,
            "dtype": "float32",                # computation dtype ("bfloat16": f32 params, bf16 convs)
            "conv_backend": "auto",            # oneDNN's convolutions where they run (Linux x86-64 CPU, float32,
                                               # a C++ compiler), else XLA's; "xla"; "onednn"
            "pretrained": None,                # torchvision resnet18 .pth for both encoders
            "encoder_blocks": [2, 2, 2, 2],    # ResNet18; smaller only for tests
            "width_divisor": 1,                # channels // divisor; > 1 only for tests
            "pose_translation_scale": 0.01,    # pose decoder output scaling (Monodepth2: 0.01 for all six)
            "pose_rotation_scale": 0.01,
            "pose_zero_init": False,           # last pose layer starts at zero (identity motions)
        },
        "loss": {
            "ssim_weight": 0.85,
            "automask": False,
            "smoothness": 1e-3,
            "consistency": 0.5,                # phase 2 only
            "rotation": 1.0,                   # phase 2 only
        },
        "f2f": {
            "adjoint": "stop",                 # stop | implicit | unrolled
            "max_steps": 20,
            "min_matches": 8,                  # fewer weighted matches: pair masked out
            "robust": None,                    # None (the paper) | huber | cauchy | biweight | consensus
        },
        "optim": {
            "learning_rate": 1e-4,
            "b1": 0.9,
            "b2": 0.999,
            "plateau_patience": 10,            # epochs without a lower mean loss before halving
            "plateau_factor": 0.5,
        },
        "train": {
            "batch_size": 4,
            "samples_per_epoch": 2000,
            "max_epochs": 1800,
            "phase2_mode": "plateau",          # "epoch": switch at phase2_epoch; "plateau": photometric plateau
            "phase2_epoch": 50,
            "phase2_patience": 10,             # epochs without photometric improvement (plateau mode)
            "phase2_min_epochs": 20,           # never switch before this epoch (plateau mode)
            "log_every": 10,                   # steps between JSON-lines step records
            "num_workers": 2,                  # loader threads
            "max_skipped_fraction": 0.1,       # stop when more of an epoch's steps are non-finite
        },
        "eval": {
            "sequences": None,                 # None: the training sequences
            "stride": 1,
            "max_frames": None,                # per sequence (None: all)
            "every": 1,                        # epochs between evaluations
            "batch_size": 16,
            "depth_frames": 16,                # frames spread over each sequence with ground-truth
                                               # depth, scored per epoch (None: every evaluated frame)
        },
    })
