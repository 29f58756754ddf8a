"""Latent figure like the paper's Fig. 5: PCA and t-SNE of held-out track-pixel decoder features,
coloured by slip, for the full method and for lambda_MM = 0.

`track_features(workdir)` reads a run's test sols and returns the decoder features at their track
pixels with each pixel's slip; `figure(path, runs)` draws one row of panels (PCA, t-SNE) per run;
`pc_slip` how much of their main variation is slip; `launch.py sweep` draws them for its rows
`ours` and `ours_no_mm` (`jtrav.sweep.latent_figure`). Projections come from scikit-learn; pixels are subsampled (seeded) so that t-SNE
stays a few seconds.
"""


import numpy as np
from jtrav import evaluate as je
from jtrav.models.decoder import sample_features
from jtrav.train import load_model

def track_features(workdir, *, split=None, max_pixels=2000, seed=0):
    """(features_NxC, slip_N) at up to max_pixels track pixels of the run's test split (seeded pick)."""
    import jax
    from flax import nnx


    model, run, config = load_model(workdir)
    source = je.eval_source(config, run, None)
    caps = config.eval.max_sizes.to_dict() if "max_sizes" in config.eval else None
    loader, _ = je.eval_loader(source, split or config.data.test_split, uncapped=False, max_sizes=caps)
    graphdef, params = nnx.split(model)

    @jax.jit
    def feats(params, batch):
        m = nnx.merge(graphdef, params)
        return sample_features(m.decoder(batch["feats"]), batch["track_uv"], batch["image_hw"])

    f, s = [], []
    for batch in loader:
        valid = batch["track_mask"] & batch["example_mask"][:, None]
        f.append(np.asarray(feats(params, batch))[valid])
        s.append(np.asarray(batch["track_slip"])[valid])
    f, s = np.concatenate(f), np.concatenate(s)
    if len(s) > max_pixels:
        pick = np.sort(np.random.default_rng(seed).choice(len(s), max_pixels, replace=False))
        f, s = f[pick], s[pick]
    return f.astype(np.float64), s.astype(np.float64)


def embed(f_NxC, *, seed=0):
    """(PCA 2-d, t-SNE 2-d) of the features."""
    from sklearn.decomposition import PCA
    from sklearn.manifold import TSNE

    pca = PCA(n_components=2, random_state=seed).fit_transform(f_NxC)
    perplexity = float(min(30.0, max(2.0, (len(f_NxC) - 1) / 3.0)))
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(f_NxC)
    return pca, tsne


def figure(path, runs):
    """runs: [(title, features_NxC, slip_N)]; one row (PCA, t-SNE) per run, a shared slip colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vmax = max(float(np.quantile(s, 0.99)) for _, _, s in runs) or 1.0
    fig, axes = plt.subplots(len(runs), 2, figsize=(10, 4.2 * len(runs)), squeeze=False)
    for i, (title, f, s) in enumerate(runs):
        for j, (name, xy) in enumerate(zip(("PCA", "t-SNE"), embed(f))):
            ax = axes[i, j]
            order = np.argsort(s)  # high slip drawn last, on top
            sc = ax.scatter(xy[order, 0], xy[order, 1], c=s[order], s=4, cmap="viridis", vmin=0, vmax=vmax)
            ax.set_title(f"{title}\n{name}, {len(s)} test track px", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(sc, ax=axes[i, :].tolist(), label="slip", shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def pc_slip(f, s):
    """|Spearman| of the first two principal components with slip: how much of the features' main
    variation is slip (a number beside the picture)."""
    from scipy.stats import spearmanr
    from sklearn.decomposition import PCA

    pcs = PCA(n_components=2, random_state=0).fit_transform(f)
    return [float(abs(spearmanr(pcs[:, k], s).statistic)) for k in range(2)]
