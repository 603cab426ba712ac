"""Weight-vector samplers over per-muscle levels (1, 10, 100 by default).

Samplers know nothing of schedulers: the Markov-chain sampler takes any ``map``-like callable
to evaluate the statistic its target needs. Every sampler returns the weights of the sampled
muscles (the analysed leg's); sample 0 is always all ones, the classic static optimisation.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SamplerError
from .formats import DataFileError, csv_numbers, read_mat
from .trial import leg_muscles  # noqa: F401  (the samplers' muscles: one leg)


def expand_weights(muscles: tuple[str, ...], sampled: tuple[str, ...], leg_weights: np.ndarray) -> np.ndarray:
    """(S, len(sampled)) weights of the sampled muscles -> (S, M) for every model muscle (1 elsewhere)."""
    index = {m: i for i, m in enumerate(muscles)}
    out = np.ones((leg_weights.shape[0], len(muscles)))
    out[:, [index[m] for m in sampled]] = leg_weights
    return out


@dataclass
class Draws:
    """What every sampler's ``sample(n)`` returns: (n, m) weight vectors in sample order. A
    Markov chain's draws (``ChainDraws``) also say where each one came from (``provenance``)."""

    weights: np.ndarray

    def provenance(self) -> dict[str, np.ndarray] | None:
        """Columns of ``RUN/sampler/trial=<t>/draws.parquet``; None: independent draws, nothing to record."""
        return None


@dataclass
class IIDSampler:
    """Independent uniform levels per muscle, seeded."""

    n_muscles: int
    levels: tuple[float, ...] = (1.0, 10.0, 100.0)
    seed: int = 0

    def draw(self, n: int) -> np.ndarray:
        rng = np.random.default_rng(self.seed)
        out = rng.choice(np.asarray(self.levels, dtype=float), size=(n, self.n_muscles))
        out[0] = 1.0
        return out

    def sample(self, n: int) -> Draws:
        return Draws(self.draw(n))


@dataclass
class ReplaySampler:
    """Rows of a weight file, mapped to the sampled muscles by name.

    Sample 0 is the all-ones reference; sample k >= 1 is row k-1 of the file. Names ending in
    ``_l`` or ``_r`` match the same muscle of either leg (the published Monte Carlo set names the
    left leg and was applied to the right).
    """

    rows: np.ndarray  # (R, K) weights
    names: tuple[str, ...]  # (K,) muscle names of the columns
    sampled: tuple[str, ...]
    strict_levels: tuple[float, ...] | None = (1.0, 10.0, 100.0)

    def __post_init__(self):
        if self.rows.ndim != 2 or self.rows.shape[1] != len(self.names):
            raise SamplerError(f"weight file has {self.rows.shape[1] if self.rows.ndim == 2 else '?'} columns "
                               f"but {len(self.names)} muscle names")
        if self.strict_levels is not None and not np.isin(self.rows, self.strict_levels).all():
            bad = np.unique(self.rows[~np.isin(self.rows, self.strict_levels)])[:5]
            raise SamplerError(f"weight file holds levels outside {self.strict_levels}: {bad.tolist()}")
        stem = lambda name: name[:-2] if name[-2:] in ("_l", "_r") else name  # noqa: E731
        by_stem = {stem(n): k for k, n in enumerate(self.names)}
        if len(by_stem) != len(self.names):
            raise SamplerError("weight file names a muscle twice")
        missing = [m for m in self.sampled if stem(m) not in by_stem]
        extra = sorted(set(by_stem) - {stem(m) for m in self.sampled})
        if missing or extra:
            raise SamplerError("weight file muscles do not match the model's analysed leg: "
                               f"missing {missing[:6]}, not in model {extra[:6]}")
        self._order = np.array([by_stem[stem(m)] for m in self.sampled])

    @property
    def available(self) -> int:
        return self.rows.shape[0] + 1

    def draw(self, n: int) -> np.ndarray:
        if n > self.available:
            raise SamplerError(f"asked for {n} samples; the weight file holds {self.rows.shape[0]} rows "
                               f"(+ the all-ones reference = {self.available})")
        out = np.ones((n, len(self.sampled)))
        out[1:] = self.rows[: n - 1][:, self._order]
        return out

    def sample(self, n: int) -> Draws:
        return Draws(self.draw(n))


def _csv_weights(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """A CSV of weights: a header of muscle names (``w_`` prefixes and a ``sample`` column allowed)."""
    import csv
    import io

    try:
        table = list(csv.reader(io.StringIO(path.read_bytes().decode("utf-8"))))
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    if not table:
        raise DataFileError(f"{path}: empty weight file (expected a header row of muscle names, then rows)")
    header = [h.strip() for h in table[0]]
    _, body = csv_numbers(path, table, header)
    if header and header[0] == "sample":
        header, body = header[1:], body[:, 1:]
    return body, tuple(h[2:] if h.startswith("w_") else h for h in header)


def _checked_weights(path: Path, rows: np.ndarray, names: tuple[str, ...]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Weights a run can use: at least one row and column, every weight finite and positive."""
    if not names:
        raise DataFileError(f"{path}: no weight columns (expected one column per muscle)")
    if rows.shape[0] == 0:
        raise DataFileError(f"{path}: no weight rows (only a header)")
    bad = ~np.isfinite(rows) | (rows <= 0)
    if bad.any():
        i, j = (int(k[0]) for k in np.nonzero(bad))
        raise DataFileError(f"{path}: row {i + 1}, column '{names[j]}': weight {rows[i, j]!r} is not a positive "
                            "finite number")
    return rows, names


def read_weight_file(path: str | Path, names_file: str | Path | None = None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Weights and column names from ``.mat`` (``W_set`` + a names file), CSV or Parquet."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"weight file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".mat":
        data = read_mat(path)
        keys = [k for k in data if not k.startswith("__")]
        if len(keys) != 1:
            raise DataFileError(f"{path}: expected one matrix, found {keys}")
        try:
            rows = np.asarray(data[keys[0]], dtype=float)
        except (TypeError, ValueError):
            raise DataFileError(f"{path}: matrix '{keys[0]}' holds values that are not numbers") from None
        names_path = Path(names_file) if names_file else path.with_name("muscle_names_left.mat")
        if not names_path.is_file():
            raise DataFileError(f"{path}: the muscle names of its columns are needed ({names_path} not found)")
        names_data = read_mat(names_path)
        nkeys = [k for k in names_data if not k.startswith("__")]
        names = tuple(str(n) for n in np.atleast_1d(names_data[nkeys[0]]))
        if rows.ndim != 2 or rows.shape[1] != len(names):
            raise DataFileError(f"{path}: a {rows.shape} matrix for {len(names)} muscle names in {names_path}")
        return _checked_weights(path, rows, names)
    if suffix == ".csv":
        return _checked_weights(path, *_csv_weights(path))
    if suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            raise DataFileError(f"{path}: not a readable Parquet file ({exc})") from None
        names = [n for n in table.column_names if n != "sample"]
        for n in names:
            if not (pa.types.is_integer(table.schema.field(n).type) or pa.types.is_floating(table.schema.field(n).type)):
                raise DataFileError(f"{path}: column '{n}' holds {table.schema.field(n).type} values, not numbers")
        rows = np.column_stack([table[n].to_numpy(zero_copy_only=False).astype(float) for n in names]) \
            if names and table.num_rows else np.zeros((table.num_rows, len(names)))
        return _checked_weights(path, rows, tuple(n[2:] if n.startswith("w_") else n for n in names))
    raise DataFileError(f"{path}: unsupported weight file format (use .mat, .csv or .parquet)")


@dataclass
class ChainDraws(Draws):
    """What a Markov chain run produced: weights (N, m) in sample order, with provenance."""

    chain: np.ndarray  # (N,) chain of each sample (-1 for the all-ones reference, sample 0)
    step: np.ndarray  # (N,) step of that chain at which the draw was kept
    acceptance: np.ndarray  # (chains,) accepted proposals / proposals, burn-in included
    log_target: np.ndarray  # (N,) log target density of each kept draw (0 for a uniform target)

    def provenance(self) -> dict[str, np.ndarray]:
        """Columns of ``RUN/sampler/trial=<t>/draws.parquet`` (besides ``sample``)."""
        return {"chain": self.chain.astype(np.int32), "step": self.step.astype(np.int64), "log_target": self.log_target}


@dataclass
class MetropolisSampler:
    """Metropolis-Hastings on {levels}^m.

    A proposal changes the level of ``k`` randomly chosen muscles, each to one of the other levels
    (uniformly), which is symmetric, so a move is accepted with probability
    min(1, pi(x') / pi(x)). ``log_target(weights (B, m)) -> (B,)`` is the log density up to a
    constant; ``None`` is the uniform target (every move accepted). Several chains run side by side;
    their proposals are evaluated in batches through ``map_fn(log_target, batches)``, so a cluster
    can evaluate them, but the sampler never imports one. Chains start from independent uniform
    draws, discard ``burn_in`` steps and keep every ``thin``-th state.
    """

    n_muscles: int
    levels: tuple[float, ...] = (1.0, 10.0, 100.0)
    seed: int = 0
    chains: int = 8
    burn_in: int = 200
    thin: int = 13
    k: int = 3
    log_target: object = None
    map_fn: object = None
    batches: int = 1

    def __post_init__(self):
        if not 1 <= self.k <= self.n_muscles:
            raise SamplerError(f"mcmc proposal size k={self.k} must be between 1 and {self.n_muscles}")
        if self.chains < 1 or self.thin < 1 or self.burn_in < 0:
            raise SamplerError("mcmc needs chains >= 1, thin >= 1, burn_in >= 0")
        if len(self.levels) < 2:
            raise SamplerError("mcmc needs at least two weight levels")

    def _evaluate(self, idx: np.ndarray) -> np.ndarray:
        if self.log_target is None:
            return np.zeros(idx.shape[0])
        from .tempering import MapEvaluator  # batches keep their order whatever the map's

        weights = np.asarray(self.levels, dtype=float)[idx]
        return MapEvaluator(self.log_target, self.map_fn, self.batches)(0, weights)

    def run(self, n: int) -> ChainDraws:
        """``n`` samples in all: sample 0 = all ones, then the chains' kept draws interleaved."""
        rng = np.random.default_rng(self.seed)
        C, m, L = self.chains, self.n_muscles, len(self.levels)
        wanted = n - 1
        per_chain = -(-wanted // C) if wanted > 0 else 0
        steps = self.burn_in + per_chain * self.thin
        state = rng.integers(0, L, size=(C, m))
        logp = self._evaluate(state)
        accepted = np.zeros(C)
        kept_idx = np.zeros((per_chain, C, m), dtype=np.int64)
        kept_logp = np.zeros((per_chain, C))
        kept_step = np.zeros((per_chain, C), dtype=np.int64)
        for t in range(1, steps + 1):
            proposal = state.copy()
            which = np.argsort(rng.random((C, m)), axis=1)[:, : self.k]
            shift = rng.integers(1, L, size=(C, self.k))
            rows = np.arange(C)[:, None]
            proposal[rows, which] = (proposal[rows, which] + shift) % L
            logp_new = self._evaluate(proposal)
            accept = np.log(rng.random(C)) < (logp_new - logp)
            state[accept], logp[accept] = proposal[accept], logp_new[accept]
            accepted += accept
            if t > self.burn_in and (t - self.burn_in) % self.thin == 0:
                j = (t - self.burn_in) // self.thin - 1
                kept_idx[j], kept_logp[j], kept_step[j] = state, logp, t
        levels = np.asarray(self.levels, dtype=float)
        order = kept_idx.reshape(-1, m)[:wanted]
        weights = np.vstack([np.ones((1, m)), levels[order]])
        chain = np.concatenate([[-1], np.tile(np.arange(C), per_chain)[:wanted]])
        step = np.concatenate([[0], kept_step.reshape(-1)[:wanted]])
        logt = np.concatenate([[0.0], kept_logp.reshape(-1)[:wanted]])
        return ChainDraws(weights, chain, step, accepted / max(steps, 1), logt)

    def draw(self, n: int) -> np.ndarray:
        return self.run(n).weights

    def sample(self, n: int) -> ChainDraws:
        return self.run(n)
