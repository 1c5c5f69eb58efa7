"""Chunked, resumable batched evaluation of candidates over Monte-Carlo samples (docs/algorithm.md §10).

:func:`run_search` is controller-independent: it takes a user function

    evaluate(candidate_batch, samples) -> {name: array (C_chunk, S, ...)}

(in practice a jitted ``vmap`` over candidates x samples of a closed-loop rollout), a pytree of
candidates with leading axis ``C`` and a pytree of samples (leading axis ``S``, passed whole to
every call). Candidates are split into chunks of ``chunk_size``; the last chunk is padded (by
repeating its last candidate, so every padded entry is a valid candidate) so that ``evaluate``
sees one shape and a jitted ``evaluate`` compiles once, and the padding is dropped afterwards.

On disk (``out_dir``)::

    manifest.json        fingerprint of the inputs, chunk layout, completed chunks (atomic)
    chunk_00000.npz      results of chunk 0 (unpadded) + its index and fingerprint (atomic)
    ...

Every file is written to a temporary file in the same directory and moved into place with
``os.replace``, so a crash leaves either the old or the new file, never a partial one. A chunk
counts as done when its file exists and carries the current fingerprint and its index; with
``resume=True`` those chunks are loaded instead of recomputed, so an interrupted search resumed
with the same inputs gives the same results as an uninterrupted one. Resuming with different
inputs (candidates, samples, chunk size or ``tag``) is refused with an error saying which differ.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from tuning.objectives import DEFAULT_PENALTY, robust_objective, validate_objective

__all__ = [
    "MANIFEST_NAME",
    "fingerprint",
    "load_search",
    "rank_candidates",
    "run_search",
    "write_results_csv",
]

MANIFEST_NAME = "manifest.json"
_FORMAT_VERSION = 1
_CHUNK_FMT = "chunk_{:05d}.npz"
_META_INDEX = "__chunk_index__"
_META_FP = "__fingerprint__"


# --------------------------------------------------------------------------------------------
# Atomic file writing
# --------------------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same dir + ``os.replace``)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def _atomic_write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# Pytree helpers
# --------------------------------------------------------------------------------------------


def _host(x: Any) -> np.ndarray:
    """A leaf as a NumPy array (typed PRNG keys as their raw uint32 data)."""
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def _leading_size(tree: Any, what: str) -> int:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError(f"run_search.{what}: expected a pytree of arrays, got no leaves")
    sizes = {int(np.shape(x)[0]) if np.ndim(x) >= 1 else None for x in leaves}
    if None in sizes or len(sizes) != 1:
        raise ValueError(
            f"run_search.{what}: every leaf needs the same leading axis, got leading sizes "
            f"{sorted(str(s) for s in sizes)}"
        )
    (n,) = sizes
    if n < 1:
        raise ValueError(f"run_search.{what}: leading axis is empty")
    return n


def _tree_hash(tree: Any) -> str:
    """SHA-256 of a pytree: its structure and every leaf's dtype, shape and bytes."""
    h = hashlib.sha256()
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h.update(str(treedef).encode())
    for x in leaves:
        is_key = isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
        a = np.ascontiguousarray(_host(x))
        h.update(f"|{'key:' if is_key else ''}{a.dtype.str}{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def fingerprint(candidates: Any, samples: Any, chunk_size: int, tag: str = "") -> dict[str, str]:
    """Hashes identifying a search's inputs.

    Returns:
      ``{"candidates", "samples", "chunk_size", "tag", "combined"}``; ``combined`` is the SHA-256
      over the others and is what chunk files carry.
    """
    parts = {
        "candidates": _tree_hash(candidates),
        "samples": _tree_hash(samples),
        "chunk_size": str(int(chunk_size)),
        "tag": str(tag),
    }
    combined = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    return {**parts, "combined": combined}


def _take_chunk(candidates: Any, start: int, stop: int, chunk_size: int) -> Any:
    """Candidates [start, stop) padded to ``chunk_size`` by repeating the last one."""
    idx = np.arange(start, start + chunk_size)
    idx = np.minimum(idx, stop - 1)
    return jax.tree_util.tree_map(lambda x: x[idx], candidates)


# --------------------------------------------------------------------------------------------
# Search
# --------------------------------------------------------------------------------------------


def _chunk_path(out_dir: Path, i: int) -> Path:
    return out_dir / _CHUNK_FMT.format(i)


def _load_chunk(path: Path, i: int, fp: str, n_rows: int) -> dict[str, np.ndarray] | None:
    """Chunk ``i`` from disk if it exists and belongs to this search, else None."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception:  # unreadable (e.g. truncated by a foreign writer): recompute
        return None
    if _META_FP not in data or _META_INDEX not in data:
        return None
    if str(data.pop(_META_FP)) != fp or int(data.pop(_META_INDEX)) != i:
        return None
    if any(np.shape(v)[:1] != (n_rows,) for v in data.values()):
        return None
    return data


def _check_result(out: Any, chunk_size: int, n_samples: int, i: int) -> dict[str, np.ndarray]:
    if not isinstance(out, Mapping) or not out:
        raise ValueError(
            f"run_search: evaluate must return a non-empty dict of arrays, got "
            f"{type(out).__name__} (chunk {i})"
        )
    res: dict[str, np.ndarray] = {}
    for k, v in out.items():
        if not isinstance(k, str) or not k or k.startswith("__"):
            raise ValueError(f"run_search: invalid result name {k!r} (chunk {i})")
        a = _host(v)
        if a.ndim < 2 or a.shape[0] != chunk_size or a.shape[1] != n_samples:
            raise ValueError(
                f"run_search: result {k!r} must have shape (chunk_size={chunk_size}, "
                f"S={n_samples}, ...), got {a.shape} (chunk {i})"
            )
        res[k] = a
    return res


def run_search(
    evaluate: Callable[[Any, Any], Mapping[str, Any]],
    candidates: Any,
    samples: Any,
    *,
    chunk_size: int,
    out_dir: str | os.PathLike[str] | None,
    resume: bool = False,
    progress: bool = True,
    tag: str = "",
    share: Callable | None = None,
) -> dict[str, np.ndarray]:
    """Evaluate every candidate on every sample, chunk by chunk, checkpointing to ``out_dir``.

    Args:
      evaluate: ``evaluate(candidate_batch, samples) -> {name: (chunk_size, S, ...)}``, with
        ``candidate_batch`` the candidates pytree restricted to ``chunk_size`` entries. Called
        with the same shapes every time (the last chunk is padded).
      candidates: pytree, every leaf with leading axis C.
      samples: pytree, every leaf with leading axis S (passed unchanged to each call).
      chunk_size: candidates per call (>= 1; clipped to C).
      out_dir: directory for the chunk files and manifest (created if missing); ``None`` keeps
        everything in memory (no checkpointing, ``resume`` must be False).
      resume: load the chunks already computed for the *same* inputs instead of recomputing. If
        ``out_dir`` holds no manifest the search starts fresh. If it holds one for different
        inputs, ``ValueError``. With ``resume=False`` an existing manifest is an error too
        (nothing is overwritten silently).
      progress: show a tqdm bar over chunks.
      tag: extra string folded into the fingerprint; put there what the arrays do not show
        (e.g. a hash of the controller/rollout configuration that ``evaluate`` closes over).
      share: ``share(compute, n, done)`` computes ``compute(j)`` for the ``n`` missing chunks,
        calling ``done(j, result)`` on each in order (default: a loop); e.g.
        :func:`experiments.launch.share` splits the chunks over the processes of a
        ``jax.distributed`` run. Several processes (``jax.process_count() > 1``, with or without
        ``share``): every process calls ``run_search`` with the same inputs and decides from the
        same files which chunks to load (a shared folder), only process 0 writes them.

    Returns:
      dict name -> NumPy array (C, S, ...): the concatenated, unpadded results.

    Raises:
      ValueError for bad inputs, a mismatched resume, or results of the wrong shape; any
      exception raised by ``evaluate`` propagates after the chunks finished before it are saved.
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int | np.integer):
        raise ValueError(f"run_search.chunk_size: expected int >= 1, got {chunk_size!r}")
    if chunk_size < 1:
        raise ValueError(f"run_search.chunk_size: expected int >= 1, got {chunk_size!r}")
    C = _leading_size(candidates, "candidates")
    S = _leading_size(samples, "samples")
    chunk_size = min(int(chunk_size), C)
    n_chunks = math.ceil(C / chunk_size)
    bounds = [(i * chunk_size, min((i + 1) * chunk_size, C)) for i in range(n_chunks)]

    writer = jax.process_index() == 0  # several processes: process 0 writes the files
    fp: dict[str, str] | None = None
    path: Path | None = None
    manifest: dict[str, Any] = {}
    if out_dir is None:
        if resume:
            raise ValueError("run_search.resume: needs an out_dir")
    else:
        path = Path(out_dir)
        path.mkdir(parents=True, exist_ok=True)
        fp = fingerprint(candidates, samples, chunk_size, tag)
        mpath = path / MANIFEST_NAME
        # (another process than 0 without resume may see process 0's fresh manifest: skip it)
        if mpath.exists() and (resume or writer):
            if not resume:
                raise ValueError(
                    f"run_search.out_dir: {str(path)!r} already holds a search ({MANIFEST_NAME}); "
                    "pass resume=True to continue it or choose a new directory"
                )
            try:
                old = json.loads(mpath.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ValueError(f"run_search: cannot read {str(mpath)!r}: {e}") from None
            old_fp = old.get("fingerprint", {})
            if old.get("version") != _FORMAT_VERSION or old_fp.get("combined") != fp["combined"]:
                changed = [
                    k
                    for k in ("candidates", "samples", "chunk_size", "tag")
                    if old_fp.get(k) != fp[k]
                ]
                raise ValueError(
                    f"run_search: cannot resume {str(path)!r}: its search was run with different "
                    f"inputs (changed: {', '.join(changed) or 'format version'}); use a new "
                    "out_dir or the original inputs"
                )
        manifest = {
            "version": _FORMAT_VERSION,
            "fingerprint": fp,
            "n_candidates": C,
            "n_samples": S,
            "chunk_size": chunk_size,
            "n_chunks": n_chunks,
            "completed": [],
            "result_keys": None,
        }

    results: list[dict[str, np.ndarray] | None] = [None] * n_chunks
    if path is not None and resume:
        assert fp is not None
        for i, (a, b) in enumerate(bounds):
            results[i] = _load_chunk(_chunk_path(path, i), i, fp["combined"], b - a)
    done = [i for i, r in enumerate(results) if r is not None]
    keys: list[str] | None = sorted(results[done[0]]) if done else None
    for i in done:
        if sorted(results[i]) != keys:  # type: ignore[arg-type]
            raise ValueError(f"run_search: chunk files in {str(path)!r} disagree on result names")
    if path is not None and writer:
        manifest["completed"] = done
        manifest["result_keys"] = keys
        _atomic_write_json(path / MANIFEST_NAME, manifest)

    todo = [i for i, r in enumerate(results) if r is None]

    def compute(j: int) -> dict[str, np.ndarray]:
        i = todo[j]
        a, b = bounds[i]
        return _check_result(evaluate(_take_chunk(candidates, a, b, chunk_size), samples),
                             chunk_size, S, i)  # fmt: skip

    with tqdm(
        total=n_chunks, initial=len(done), disable=not progress, unit="chunk", desc="search"
    ) as bar:

        def finish(j: int, out: dict[str, np.ndarray]) -> None:
            nonlocal keys
            i = todo[j]
            a, b = bounds[i]
            out = {k: v[: b - a] for k, v in out.items()}
            if keys is None:
                keys = sorted(out)
            elif sorted(out) != keys:
                raise ValueError(
                    f"run_search: evaluate returned results {sorted(out)} on chunk {i}, "
                    f"expected {keys}"
                )
            if path is not None and writer:
                assert fp is not None
                _atomic_write_npz(
                    _chunk_path(path, i),
                    {**out, _META_INDEX: np.asarray(i), _META_FP: np.asarray(fp["combined"])},
                )
                manifest["completed"] = sorted([*manifest["completed"], i])
                manifest["result_keys"] = keys
                _atomic_write_json(path / MANIFEST_NAME, manifest)
            results[i] = out
            bar.update(1)

        if share is None:
            for j in range(len(todo)):
                finish(j, compute(j))
        else:
            share(compute, len(todo), finish)

    assert keys is not None
    return {k: np.concatenate([r[k] for r in results], axis=0) for k in keys}  # type: ignore[index]


def load_search(out_dir: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Results of a finished search from its directory (no recomputation).

    Returns:
      dict name -> (C, S, ...) arrays, as :func:`run_search` returned them.

    Raises:
      ValueError if the manifest is missing or some chunk is missing / not from this search.
    """
    path = Path(out_dir)
    mpath = path / MANIFEST_NAME
    if not mpath.exists():
        raise ValueError(f"load_search: no {MANIFEST_NAME} in {str(path)!r}")
    m = json.loads(mpath.read_text())
    C, cs, n_chunks = m["n_candidates"], m["chunk_size"], m["n_chunks"]
    fp = m["fingerprint"]["combined"]
    chunks = []
    for i in range(n_chunks):
        a, b = i * cs, min((i + 1) * cs, C)
        r = _load_chunk(_chunk_path(path, i), i, fp, b - a)
        if r is None:
            raise ValueError(
                f"load_search: chunk {i} of {n_chunks} missing or invalid in {str(path)!r} "
                "(resume the search to complete it)"
            )
        chunks.append(r)
    keys = sorted(chunks[0])
    return {k: np.concatenate([r[k] for r in chunks], axis=0) for k in keys}


# --------------------------------------------------------------------------------------------
# Ranking and tables
# --------------------------------------------------------------------------------------------


def _path_name(path: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for p in path:
        if isinstance(p, jax.tree_util.GetAttrKey):
            parts.append(("." if parts else "") + p.name)
        elif isinstance(p, jax.tree_util.DictKey):
            parts.append(("." if parts else "") + str(p.key))
        elif isinstance(p, jax.tree_util.SequenceKey):
            parts.append(f"[{p.idx}]")
        else:
            parts.append(str(p))
    return "".join(parts) or "candidate"


def _candidate_columns(candidates: Any, C: int) -> dict[str, np.ndarray]:
    """Flatten a candidates pytree into columns of shape (C,)."""
    cols: dict[str, np.ndarray] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(candidates)[0]:
        a = _host(leaf)
        if a.shape[:1] != (C,):
            raise ValueError(
                f"rank_candidates.candidates: leaf {_path_name(path)!r} has leading axis "
                f"{a.shape[:1]}, expected ({C},)"
            )
        name = _path_name(path)
        if a.ndim == 1:
            cols[name] = a
        else:
            for idx in np.ndindex(*a.shape[1:]):
                cols[name + "".join(f"[{j}]" for j in idx)] = a[(slice(None), *idx)]
    return cols


def _py(x: Any) -> Any:
    """NumPy scalar -> Python scalar (for CSV / JSON)."""
    return x.item() if isinstance(x, np.generic) else x


def rank_candidates(
    results: Mapping[str, Any],
    objective_kind: str,
    *,
    cost_key: str = "cost",
    diverged_key: str | None = "diverged",
    penalty: float = DEFAULT_PENALTY,
    candidates: Any = None,
    summary_keys: Sequence[str] = (),
    **objective_opts: Any,
) -> list[dict[str, Any]]:
    """Rank candidates by a robust objective over their samples (best first).

    Args:
      results: output of :func:`run_search`; ``results[cost_key]`` is (C, S), and
        ``results[diverged_key]`` (C, S) bool if ``diverged_key`` is not None (a missing key is
        an error, not "nothing diverged").
      objective_kind: ``"mean" | "mean_plus_kstd" | "cvar" | "worst_case"``.
      penalty: cost given to diverged / non-finite samples.
      candidates: optional candidates pytree (leading axis C) whose leaves become columns
        (``name`` for (C,) leaves, ``name[j]`` for (C, k) leaves).
      summary_keys: further result names of shape (C, S) or (C, S, k) reported as
        ``mean_<key>`` (``mean_<key>[j]``): the mean over the *non-diverged* samples (NaN when all
        diverged), as a descriptive column; ranking uses only the robust objective.
      **objective_opts: ``alpha`` / ``kappa`` for the objective.

    Returns:
      list of dicts sorted by objective ascending (ties: fewer diverged, then lower index), each
      with ``rank`` (1-based), ``index`` (candidate index), ``objective``, ``n_diverged``,
      ``frac_diverged``, the candidate columns and the summary columns.
    """
    validate_objective(objective_kind, {**objective_opts, "penalty": penalty})
    if cost_key not in results:
        raise ValueError(f"rank_candidates.cost_key: {cost_key!r} not in results {sorted(results)}")
    costs = np.asarray(results[cost_key])
    if costs.ndim != 2:
        raise ValueError(
            f"rank_candidates: results[{cost_key!r}] must be (C, S), got shape {costs.shape}"
        )
    C, S = costs.shape
    if diverged_key is None:
        div = np.zeros((C, S), dtype=bool)
    else:
        if diverged_key not in results:
            raise ValueError(
                f"rank_candidates.diverged_key: {diverged_key!r} not in results "
                f"{sorted(results)} (pass diverged_key=None if the rollouts flag none)"
            )
        div = np.asarray(results[diverged_key]).astype(bool)
        if div.shape != (C, S):
            raise ValueError(
                f"rank_candidates: results[{diverged_key!r}] must be ({C}, {S}), got {div.shape}"
            )
    objective = jax.jit(
        lambda c, d: robust_objective(c, d, objective_kind, penalty=penalty, **objective_opts)
    )
    ov = objective(jnp.asarray(costs), jnp.asarray(div))
    value = np.asarray(ov.value)
    n_div = np.asarray(ov.n_diverged)
    frac = np.asarray(ov.frac_diverged)
    bad = div | ~np.isfinite(costs)

    cand_cols = _candidate_columns(candidates, C) if candidates is not None else {}
    summ_cols: dict[str, np.ndarray] = {}
    for key in summary_keys:
        if key not in results:
            raise ValueError(f"rank_candidates.summary_keys: {key!r} not in results")
        a = np.asarray(results[key], dtype=np.float64)
        if a.shape[:2] != (C, S):
            raise ValueError(
                f"rank_candidates: results[{key!r}] must be ({C}, {S}, ...), got {a.shape}"
            )
        ok = ~bad.reshape(C, S, *([1] * (a.ndim - 2)))
        cnt = ok.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            m = np.where(ok, a, 0.0).sum(axis=1) / cnt
        m = np.where(cnt > 0, m, np.nan)
        if m.ndim == 1:
            summ_cols[f"mean_{key}"] = m
        else:
            for idx in np.ndindex(*m.shape[1:]):
                summ_cols[f"mean_{key}" + "".join(f"[{j}]" for j in idx)] = m[(slice(None), *idx)]

    order = np.lexsort((np.arange(C), n_div, value))
    rows: list[dict[str, Any]] = []
    for rank, i in enumerate(order, start=1):
        row: dict[str, Any] = {
            "rank": rank,
            "index": int(i),
            "objective": float(value[i]),
            "n_diverged": int(n_div[i]),
            "frac_diverged": float(frac[i]),
        }
        for name, col in cand_cols.items():
            row[name] = _py(col[i])
        for name, col in summ_cols.items():
            row[name] = _py(col[i])
        rows.append(row)
    return rows


def write_results_csv(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """Write rows (e.g. from :func:`rank_candidates`) to a CSV file atomically.

    Columns are the union of the rows' keys in order of first appearance; missing entries are
    empty; floats are written with ``repr`` (round-trip precision).
    """
    path = Path(path)
    cols: dict[str, None] = {}
    for r in rows:
        for k in r:
            cols.setdefault(k, None)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(cols))
    for r in rows:
        w.writerow([_fmt(r.get(k, "")) for k in cols])
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(path, buf.getvalue().encode())


def _fmt(x: Any) -> Any:
    x = _py(x)
    if isinstance(x, float):
        return repr(x)
    return x
