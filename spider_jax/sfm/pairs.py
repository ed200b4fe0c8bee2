"""Image pairs to match: ``exhaustive``, ``sequential:K`` (video) and ``retrieval:K`` (global descriptors).

Pairs are index pairs ``(i, j)`` with ``i < j`` into the sorted image list: symmetric (``(j, i)`` is the
same pair) and de-duplicated by construction.

Retrieval ranks images by the cosine similarity of a global descriptor. With SPIDER it is the frozen
MASt3R encoder's output tokens, mean-pooled and L2-normalised (MASt3R-SfM retrieves from its encoder
features too; it adds a learned codebook we do not have). Without a SPIDER model (SIFT, the oracle) it is
:class:`SiftVladDescriptor`, the classic image-retrieval recipe (COLMAP retrieves with a vocabulary tree
on SIFT): RootSIFT features, a small k-means vocabulary learned from a bounded sample of the images'
own features (no downloaded vocabulary), VLAD. :func:`thumbnail_descriptor` (a colour thumbnail) is
kept for comparison: it is not shift invariant, so it misses neighbours that are a few dozen pixels apart.
"""

from __future__ import annotations

import numpy as np


def parse_pairs_spec(spec: str) -> tuple[str, int]:
    """``'exhaustive'`` -> ``('exhaustive', 0)``; ``'sequential:K'`` / ``'retrieval:K'`` -> ``(kind, K)``."""
    kind, _, k = spec.partition(":")
    if kind == "exhaustive" and not k:
        return kind, 0
    if kind in ("sequential", "retrieval"):
        try:
            n = int(k)
        except ValueError:
            n = 0
        if n >= 1:
            return kind, n
    raise ValueError(f"--pairs {spec!r}: use 'exhaustive', 'sequential:K' or 'retrieval:K' with K >= 1")


def _canonical(pairs) -> list[tuple[int, int]]:
    return sorted({(min(i, j), max(i, j)) for i, j in pairs if i != j})


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def sequential_pairs(n: int, k: int) -> list[tuple[int, int]]:
    """Each image with the next ``k`` (images sorted by name, as video frames are)."""
    return _canonical((i, j) for i in range(n) for j in range(i + 1, min(n, i + k + 1)))


def retrieval_pairs(descriptors: np.ndarray, k: int, max_block: int = 1 << 24) -> list[tuple[int, int]]:
    """Each image with its ``k`` most similar others (cosine); the union of both directions.

    The similarities are computed a block of rows at a time (at most ``max_block`` of them, 128 MB of
    float64; float32 descriptors are ranked in float32): memory is O(N) per row, never the O(N^2)
    matrix. Ties go to the lower index.
    """
    d = np.asarray(descriptors)
    d = d.astype(np.float32 if d.dtype == np.float32 else np.float64)  # float32 VLADs stay float32: half the memory
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    n = len(d)
    k = min(k, n - 1)
    rows = max(1, max_block // max(n, 1))
    pairs = set()
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        # One row at a time through BLAS (matrix-vector): a row's similarities do not depend on the block.
        sim = np.stack([d @ d[i] for i in range(start, stop)])
        sim[np.arange(stop - start), np.arange(start, stop)] = -np.inf
        top = np.argsort(-sim, axis=1, kind="stable")[:, :k]
        pairs.update((min(i, j), max(i, j)) for i, row in zip(range(start, stop), top.tolist()) for j in row if j != i)
    return sorted(pairs)


def make_pairs(spec: str, n: int, descriptors=None) -> list[tuple[int, int]]:
    kind, k = parse_pairs_spec(spec)
    if kind == "exhaustive":
        return exhaustive_pairs(n)
    if kind == "sequential":
        return sequential_pairs(n, k)
    if descriptors is None:
        raise ValueError("retrieval pairs need global descriptors")
    return retrieval_pairs(descriptors, k)


def thumbnail_descriptor(image: np.ndarray, size: int = 16) -> np.ndarray:
    """Fallback global descriptor: a ``size x size`` colour thumbnail, zero-mean and unit-norm per channel."""
    import cv2

    t = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA).astype(np.float64)
    t -= t.mean(axis=(0, 1))
    return (t / max(np.linalg.norm(t), 1e-12)).reshape(-1)


def _pooled_tokens(model, img):
    return model.backbone.encode(img)["out"].mean(axis=1)


class SpiderGlobalDescriptor:
    """Mean-pooled, L2-normalised encoder tokens of SPIDER's backbone (the 512 resize of the matcher),
    jitted as the matcher's passes are (:class:`spider_jax.inference.Pass`: no copy of the weights per call)."""

    name = "spider_pooled_encoder"

    def __init__(self, matcher):
        from spider_jax.inference import Pass

        self.matcher = matcher
        self._encode = Pass(_pooled_tokens)

    def describe(self) -> dict:
        return {"descriptor": self.name, "coarse_size": self.matcher.coarse_size}

    def __call__(self, image: np.ndarray) -> np.ndarray:
        import jax.numpy as jnp

        from spider_jax.preprocess import resize_image_with_intrinsics

        img = resize_image_with_intrinsics(image, self.matcher.coarse_size).img
        d = np.asarray(self._encode(self.matcher.model, jnp.asarray(img[None])))[0].astype(np.float64)
        return d / max(np.linalg.norm(d), 1e-12)


def _rootsift(image: np.ndarray, sift) -> np.ndarray:
    """RootSIFT (L1-normalised, square-rooted SIFT: Hellinger distance by a dot product), ``(n, 128)`` float32."""
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    _, desc = sift.detectAndCompute(np.ascontiguousarray(gray, np.uint8), None)
    if desc is None:
        return np.zeros((0, 128), np.float32)
    return np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 20) -> np.ndarray:
    """Lloyd's k-means with k-means++ seeding; an empty cluster is re-seeded at the worst-fitted point."""
    x = np.asarray(x, np.float64)
    sq = (x * x).sum(1)
    centres = [x[rng.integers(len(x))]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        centres.append(x[rng.choice(len(x), p=p)])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = np.stack(centres)
    for _ in range(iters):
        dist = sq[:, None] - 2 * x @ c.T + (c * c).sum(1)[None]
        label = dist.argmin(1)
        counts = np.bincount(label, minlength=k)
        new = np.zeros_like(c)
        np.add.at(new, label, x)
        misfit = dist[np.arange(len(x)), label]
        for w in np.flatnonzero(counts == 0):  # each empty word takes a different worst-fitted point
            far = int(misfit.argmax())
            new[w], counts[w], misfit[far] = x[far], 1, -np.inf
        c = new / counts[:, None]
    return c.astype(np.float32)


class SiftVladDescriptor:
    """Retrieval without a learned model: VLAD over RootSIFT with a vocabulary from the images themselves.

    Two streaming passes over the images: :meth:`fit` keeps at most ``per_image`` random features of each
    image (of a random ``max_sample / per_image`` images when their number is known) in a reservoir of at
    most ``max_sample`` rows (memory bounded whatever the number of images) and clusters it into
    ``n_words`` visual words; :meth:`__call__` then describes one image: the sum of its
    features' residuals to their nearest word, each word's block L2-normalised (intra-normalisation),
    signed square root (power normalisation), L2-normalised: ``n_words * 128`` float32 (32 kB by
    default). Orderless, so it does not care where in the image the shared content sits. Deterministic
    given ``seed``.
    """

    name = "sift_vlad"

    def __init__(self, n_words: int = 64, per_image: int = 64, max_sample: int = 20000, max_features: int = 1000,
                 seed: int = 0):  # fmt: skip
        import cv2

        if n_words < 1 or per_image < 1 or max_sample < n_words:
            raise ValueError(f"SiftVladDescriptor: need n_words >= 1, per_image >= 1, max_sample >= n_words; got "
                             f"{n_words}, {per_image}, {max_sample}")  # fmt: skip
        self.n_words, self.per_image, self.max_sample, self.seed = n_words, per_image, max_sample, seed
        self.max_features = max_features
        self._sift = cv2.SIFT_create(nfeatures=max_features)
        self.words: np.ndarray | None = None
        self.sample_rows = 0  # the reservoir's size after fit (tests: bounded by max_sample)

    def describe(self) -> dict:
        return {"descriptor": self.name, "n_words": self.n_words, "per_image": self.per_image,
                "max_sample": self.max_sample, "max_features": self.max_features, "seed": self.seed}  # fmt: skip

    def fit(self, images, n: int | None = None) -> SiftVladDescriptor:
        """Pass 1: the vocabulary from a bounded random sample of the features of ``images`` (an iterable).

        With ``n``, the number of images, only a random ``ceil(max_sample / per_image)`` of them (all, if
        fewer) are described: pass 1 then costs at most that many SIFT extractions, whatever ``n``.
        """
        rng = np.random.default_rng(self.seed)
        chosen = None
        if n is not None and n * self.per_image > self.max_sample:
            chosen = set(rng.choice(n, -(-self.max_sample // self.per_image), replace=False).tolist())
        sample = np.zeros((self.max_sample, 128), np.float32)
        seen = 0
        for i, image in enumerate(images):
            if chosen is not None and i not in chosen:
                continue
            f = _rootsift(image, self._sift)
            if len(f) > self.per_image:
                f = f[np.sort(rng.choice(len(f), self.per_image, replace=False))]
            for row in f:  # reservoir sampling (algorithm R): each feature kept with equal probability
                slot = seen if seen < self.max_sample else int(rng.integers(seen + 1))
                if slot < self.max_sample:
                    sample[slot] = row
                seen += 1
        self.sample_rows = min(seen, self.max_sample)
        if self.sample_rows < self.n_words:
            raise ValueError(f"retrieval: {self.sample_rows} SIFT features in all the images, fewer than the "
                             f"{self.n_words} visual words; textureless images?")  # fmt: skip
        self.words = _kmeans(sample[: self.sample_rows], self.n_words, rng)
        return self

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Pass 2: one image's VLAD vector (float32, unit norm; zero for an image without features)."""
        if self.words is None:
            raise RuntimeError("SiftVladDescriptor: call fit(images) first")
        f = _rootsift(image, self._sift)
        w = self.words
        v = np.zeros_like(w)
        if len(f):
            label = ((f * f).sum(1)[:, None] - 2 * f @ w.T + (w * w).sum(1)[None]).argmin(1)
            np.add.at(v, label, f - w[label])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        v = (np.sign(v) * np.sqrt(np.abs(v))).reshape(-1)
        return v / max(float(np.linalg.norm(v)), 1e-12)
