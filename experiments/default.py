"""The main job's experiment: the default synthetic world, texture-bank stand-in encoder.

    python launch.py train --config experiments/default.py --workdir runs/default
    python launch.py evaluate --workdir runs/default

(`python launch.py` with no arguments runs simulate -> features -> these two; its features are
made at 238 x 322, ~the default world's native 240 x 320, so 17 x 23 patches of 14 px.)
Stage 1 trains a 0.44M-parameter decoder (width 128, 2 blocks) and the proprio encoder for 400
steps of 8 images; stage 2 fits the quantile head on the calib sols for 200 steps. The paper's
~5M decoder is `--config.model.width=320 --config.model.depth=4 --config.model.heads=5`, about
10x slower than this on a 2-core CPU. Expected: about 2 minutes of training on 2 CPU cores (the
whole main job ~7.5 minutes from a fresh clone), then on the default world's test sols, with the
stereo geometry channels the main job appends to the tokens, a protocol AUROC of ~0.79 and a
slip-only AUROC of ~0.69 (the README; docs/evaluation.md has the tables, their intervals over test
sols and the spread over five training seeds).

Arguments (`experiments/default.py:ARG`): `fake` trains on random batches (no dataset needed).
"""

import ml_collections


def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.num_devices = 0  # 0: every local device
    c.log_every = 20
    c.ckpt_every = 100
    c.keep_checkpoints = 2

    c.data = dict(source="tfds", dir="data/default/features", batch_size=8, train_split="train",
                  calib_split="calib", test_split="test", num_threads=2, prefetch=2,
                  max_sizes=dict(track=384, seg=8, neg=96, mask=192, dense=384))
    # shapes of random batches for source="fake" (tests, benchmarks)
    c.data.fake = dict(grid=(6, 8), dim=32, psd_dim=16, image_hw=(48, 64), batches_per_epoch=4,
                       sizes=dict(P=32, S=4, M=8, Q=16, R=24))

    c.model = dict(width=128, depth=2, heads=4, mlp_ratio=4, out_dim=64, ref_grid=(16, 16),
                   dropout=0.0, dtype="float32", proprio_hidden=128, head_hidden=64)

    # Stage 1: L_train = (1 - w_mask) L_rank + w_mask L_mask + lambda_mm L_MM.
    # temperature DIVIDES the rank and mask logits (f_i . f_j / temperature); mm_logit_scale
    # MULTIPLIES the multimodal ones (mm_logit_scale * f_i . z_s = 1 / temperature of L_MM):
    # a CLIP-style temperature of 0.1 for L_MM is mm_logit_scale=10.
    c.stage1 = dict(steps=400, lr=1e-3, warmup_steps=40, final_lr_frac=0.02, weight_decay=1e-4,
                    grad_clip=1.0, b1=0.9, b2=0.999, temperature=0.1, mm_logit_scale=10.0,
                    w_mask=0.05, lambda_mm=1.0, rank_by_segment=False)
    # Stage 2: pinball loss of the quantile head on the calib sols, decoder frozen
    c.stage2 = dict(steps=200, lr=3e-3, warmup_steps=20, final_lr_frac=0.02, weight_decay=0.0,
                    grad_clip=1.0, b1=0.9, b2=0.999)

    # Evaluation scores every stored pixel (uncapped=True); max_sizes are the caps of a pipeline
    # without an uncapped read. rock_band_m: rocks are scored against driven ground at the same
    # stereo range, 3-5 m, the middle of the ~1.5-7.5 m the tracks of the 6 m drive cover (fixed
    # from that geometry before any run). Intervals: 95% over n_boot resamples of the test sols.
    c.eval = dict(unsafe_quantile=0.9, num_figures=3, hazard_width=320, batch_size=8,
                  max_sizes=dict(track=1024, seg=8, neg=256, mask=1, dense=1024),
                  uncapped=True, rock_band_m=(3.0, 5.0), n_boot=1000, boot_seed=0, q50_bands=5)

    if arg == "fake":
        c.data.source = "fake"
    elif arg:
        raise ValueError(f"experiments/default.py: unknown argument {arg!r} (known: fake)")
    return c
