"""vadf.Policy: a checkpoint the `vadf` binary trained, predicting from Python."""

import pytest
import torch

import vadf


def test_predict_returns_the_executed_rows_of_the_chunk(checkpoint):
    p = vadf.Policy.load(str(checkpoint))
    d = p.dims
    assert (d["state_dim"], d["action_dim"], d["horizon"], d["n_obs_steps"]) == (8, 3, 16, 2)
    robot = vadf.Robot("sim", task="pick-place")
    history = [robot.reset(0)]
    history.append(robot.act(torch.tensor([0.5, 0.5, 0.0]))[0])
    out = p.predict(history, n_denoise_steps=5, n_action_steps=6, generator=torch.Generator().manual_seed(0))
    assert out["action"].shape == (6, 3) and out["action_pred"].shape == (16, 3)
    assert torch.equal(out["action"], out["action_pred"][1:7])
    assert bool(torch.isfinite(out["action_pred"]).all())
    # same noise, same chunk; other noise or fewer steps, another chunk
    again = p.predict(history, 5, 6, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out["action_pred"], again["action_pred"])
    assert not torch.equal(out["action_pred"], p.predict(history, 5, 6, torch.Generator().manual_seed(1))["action_pred"])
    assert not torch.equal(out["action_pred"], p.predict(history, 3, 6, torch.Generator().manual_seed(0))["action_pred"])
    # a one-entry history is padded with its first entry, as DP's env runner does
    assert p.predict(history[:1], 2)["action"].shape == (d["n_action_steps"], 3)


def test_bad_input_is_an_exception(checkpoint, tmp_path):
    p = vadf.Policy(str(checkpoint))
    with pytest.raises(vadf.VadfError, match="state"):
        p.predict([{"state": torch.zeros(5)}], 2)
    with pytest.raises(vadf.InvalidError, match="n_action_steps 40 is out of range"):
        p.predict([{"state": torch.zeros(8)}], 2, 40)
    with pytest.raises(vadf.InvalidError, match="empty"):
        p.predict([], 2)
    with pytest.raises(vadf.InvalidError, match="not a complete vadf checkpoint directory"):
        vadf.Policy(str(tmp_path / "missing"))
    with pytest.raises(vadf.InvalidError, match="weights"):
        vadf.Policy(str(checkpoint), weights="best")


def test_native_calls_release_the_gil(checkpoint):
    # a Python thread keeps running while a chunk is denoised natively
    import threading
    import time

    p = vadf.Policy(str(checkpoint))
    history = [{"state": torch.zeros(8)}]
    p.predict(history, 1)  # warm
    ticks, done = [0], threading.Event()

    def count():
        while not done.is_set():
            ticks[0] += 1
            time.sleep(0.001)

    t = threading.Thread(target=count)
    t.start()
    t0 = time.perf_counter()
    p.predict(history, 100)
    elapsed = time.perf_counter() - t0
    done.set()
    t.join()
    # at least a tenth of the 1 ms ticks the call's duration allows
    assert ticks[0] >= max(3, int(0.1 * elapsed / 0.001)), (ticks[0], elapsed)
