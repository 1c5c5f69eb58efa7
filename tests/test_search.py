"""Chunked resumable search: batched = looped, chunked = unchunked, resumed = uninterrupted."""

import csv
import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning.search import load_search, rank_candidates, run_search, write_results_csv

TOL = dict(rtol=1e-12, atol=1e-12)


class Cand(NamedTuple):
    kp: jax.Array  # (C,)
    w: jax.Array  # (C, 2)


class Samp(NamedTuple):
    a: jax.Array  # (S,)
    key: jax.Array  # (S,) noise keys


C, S = 7, 4
KP = jnp.linspace(0.5, 2.0, C)
CANDS = Cand(kp=KP, w=jnp.stack([KP, 1.0 / KP], axis=1))
SAMPS = Samp(a=jnp.linspace(0.8, 1.2, S), key=jax.random.split(jax.random.key(0), S))


def rollout(c, s):
    """A toy 'rollout' of one candidate on one sample: cost, diverged flag, a vector metric."""
    noise = 0.01 * jax.random.normal(s.key, ())
    cost = (c.kp * s.a - 1.0) ** 2 + c.w[1] * 0.1 + noise
    return {"cost": cost, "diverged": c.kp * s.a > 2.2, "metric": jnp.stack([cost, c.kp * s.a])}


TRACES = []


@jax.jit
def evaluate(cb, samples):
    TRACES.append(jax.tree_util.tree_map(jnp.shape, cb))
    over_s = jax.vmap(rollout, in_axes=(None, 0))
    return jax.vmap(over_s, in_axes=(0, None))(cb, samples)


def looped():
    one = jax.jit(rollout)  # single candidate, single sample
    out = {
        "cost": np.zeros((C, S)),
        "diverged": np.zeros((C, S), bool),
        "metric": np.zeros((C, S, 2)),
    }
    for i in range(C):
        ci = jax.tree_util.tree_map(lambda x, i=i: x[i], CANDS)
        for j in range(S):
            sj = jax.tree_util.tree_map(lambda x, j=j: x[j], SAMPS)
            r = one(ci, sj)
            for k in out:
                out[k][i, j] = np.asarray(r[k])
    return out


def assert_results_equal(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
        np.testing.assert_allclose(a[k], b[k], **TOL)


def test_batched_equals_looped_and_chunked_equals_unchunked(tmp_path):
    ref = looped()
    full = run_search(evaluate, CANDS, SAMPS, chunk_size=C, out_dir=None, progress=False)
    for k in ref:
        np.testing.assert_allclose(full[k], ref[k], rtol=1e-12, atol=1e-12)
    TRACES.clear()
    chunked = run_search(
        evaluate, CANDS, SAMPS, chunk_size=3, out_dir=tmp_path / "c", progress=False
    )
    assert_results_equal(chunked, full)
    # 3 chunks of 3 (last padded from 1): one compilation
    assert len(TRACES) == 1 and TRACES[0].kp == (3,)
    assert_results_equal(load_search(tmp_path / "c"), full)
    m = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert m["completed"] == [0, 1, 2] and m["n_chunks"] == 3
    assert not list((tmp_path / "c").glob("*.tmp"))  # no temp files left behind


def test_resume_after_interruption_equals_uninterrupted(tmp_path):
    ref = run_search(evaluate, CANDS, SAMPS, chunk_size=2, out_dir=None, progress=False)
    calls = []

    def failing(cb, samples):
        calls.append(float(cb.kp[0]))
        if len(calls) == 3:  # chunk k = 2 of 4
            raise RuntimeError("simulated interruption")
        return evaluate(cb, samples)

    d = tmp_path / "r"
    with pytest.raises(RuntimeError, match="simulated interruption"):
        run_search(failing, CANDS, SAMPS, chunk_size=2, out_dir=d, progress=False)
    assert sorted(p.name for p in d.glob("chunk_*.npz")) == ["chunk_00000.npz", "chunk_00001.npz"]
    # resume=False on an existing search is refused (nothing overwritten silently)
    msg = r"already holds a search \(manifest.json\); pass resume=True"
    with pytest.raises(ValueError, match=msg):
        run_search(evaluate, CANDS, SAMPS, chunk_size=2, out_dir=d, progress=False)
    seen = []

    def counting(cb, samples):
        seen.append(float(cb.kp[0]))
        return evaluate(cb, samples)

    res = run_search(counting, CANDS, SAMPS, chunk_size=2, out_dir=d, resume=True, progress=False)
    assert_results_equal(res, ref)
    np.testing.assert_allclose(seen, [KP[4], KP[6]], **TOL)  # only chunks 2 and 3 recomputed
    # resuming a complete search recomputes nothing
    seen.clear()
    res2 = run_search(counting, CANDS, SAMPS, chunk_size=2, out_dir=d, resume=True, progress=False)
    assert seen == []
    assert_results_equal(res2, ref)


def test_changed_inputs_refuse_resume(tmp_path):
    d = tmp_path / "x"
    run_search(evaluate, CANDS, SAMPS, chunk_size=2, out_dir=d, progress=False)
    changed = CANDS._replace(kp=CANDS.kp.at[3].add(1e-9))
    with pytest.raises(ValueError, match=r"cannot resume .* \(changed: candidates\)"):
        run_search(evaluate, changed, SAMPS, chunk_size=2, out_dir=d, resume=True, progress=False)
    other = SAMPS._replace(key=jax.random.split(jax.random.key(1), S))
    with pytest.raises(ValueError, match=r"\(changed: samples\)"):
        run_search(evaluate, CANDS, other, chunk_size=2, out_dir=d, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"\(changed: chunk_size\)"):
        run_search(evaluate, CANDS, SAMPS, chunk_size=3, out_dir=d, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"\(changed: tag\)"):
        run_search(
            evaluate, CANDS, SAMPS, chunk_size=2, out_dir=d, resume=True, progress=False, tag="N=5"
        )


def test_input_and_result_validation(tmp_path):
    with pytest.raises(ValueError, match=r"run_search\.chunk_size: expected int >= 1, got 0"):
        run_search(evaluate, CANDS, SAMPS, chunk_size=0, out_dir=None, progress=False)
    bad = Cand(kp=KP, w=jnp.ones((C + 1, 2)))
    with pytest.raises(ValueError, match=r"run_search\.candidates: every leaf needs the same"):
        run_search(evaluate, bad, SAMPS, chunk_size=2, out_dir=None, progress=False)
    with pytest.raises(ValueError, match=r"result 'cost' must have shape \(chunk_size=2, S=4"):
        run_search(
            lambda cb, s: {"cost": jnp.zeros((2,))},
            CANDS,
            SAMPS,
            chunk_size=2,
            out_dir=None,
            progress=False,
        )


def test_rank_and_csv(tmp_path):
    res = run_search(evaluate, CANDS, SAMPS, chunk_size=4, out_dir=None, progress=False)
    rows = rank_candidates(
        res, "cvar", alpha=0.5, penalty=100.0, candidates=CANDS, summary_keys=["metric"]
    )
    assert [r["rank"] for r in rows] == list(range(1, C + 1))
    obj = [r["objective"] for r in rows]
    assert obj == sorted(obj)
    # objective recomputed directly: penalised costs, CVaR_0.5 of 4 samples = mean of worst 2
    pen = np.where(res["diverged"], 100.0, res["cost"])
    want = np.sort(pen, 1)[:, 2:].mean(1)
    for r in rows:
        i = r["index"]
        np.testing.assert_allclose(r["objective"], want[i], rtol=1e-12)
        assert r["n_diverged"] == int(res["diverged"][i].sum())
        np.testing.assert_allclose(r["kp"], float(KP[i]), **TOL)
        np.testing.assert_allclose(r["w[1]"], 1.0 / float(KP[i]), rtol=1e-12)
        ok = ~res["diverged"][i]
        if ok.any():
            np.testing.assert_allclose(r["mean_metric[0]"], res["metric"][i, ok, 0].mean(), **TOL)
        else:
            assert np.isnan(r["mean_metric[0]"])
    assert rows[-1]["n_diverged"] > 0  # the large gains diverge and rank last
    path = tmp_path / "t" / "rank.csv"
    write_results_csv(path, rows)
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert len(back) == C and list(back[0]) == list(rows[0])
    assert float(back[0]["objective"]) == rows[0]["objective"]  # repr round-trips exactly
    with pytest.raises(ValueError, match=r"rank_candidates\.diverged_key: 'div' not in results"):
        rank_candidates(res, "mean", diverged_key="div")
