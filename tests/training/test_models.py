"""The torch zoo on tiny learnable data: shapes, loss falls, camera channels, checkpoints."""

import numpy as np
import pytest
import torch

from training.checkpoint import load_checkpoint, save_checkpoint
from training.models import CNNEncoder, Normalizer, Seq2Seq, build_model

torch.set_num_threads(1)
B, T, P, F, D = 64, 10, 5, 12, 8


def make_batch(
    k: int = 2, n_cameras: int = 0, uses: tuple[str, ...] = ("x", "emb", "img"), seed: int = 0
) -> dict[str, torch.Tensor]:
    """x, emb, img and y where y is linear in what ``uses`` names (x's last frame, the last
    frame's mean embedding, the image's brightness) plus a little noise: learnable from it."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, F, generator=g)  # (B, T, F)
    emb = torch.randn(B, T, max(n_cameras, 1), D, generator=g)  # (B, T, C, D)
    level = torch.rand(B, generator=g)  # (B,) image brightness in [0, 1]
    img = (level[:, None, None, None] * 200 + torch.rand(B, 3, 24, 32, generator=g) * 55).to(
        torch.uint8
    )  # (B, 3, H, W)
    terms = {
        "x": x[:, -1] @ torch.randn(F, P * k, generator=g) * 0.5,
        "emb": emb[:, -1].mean(1) @ torch.randn(D, P * k, generator=g) * 0.5,
        "img": (level[:, None] - 0.5) * torch.randn(1, P * k, generator=g) * 4.0,
    }
    signal = sum(terms[u] for u in uses if u != "emb" or n_cameras)  # (B, P*K)
    y = (signal + 0.05 * torch.randn(B, P * k, generator=g)).view(B, P, k)  # (B, P, K)
    return {"x": x, "emb": emb if n_cameras else None, "img": img, "y": y}


def inputs(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: batch[k] for k in model.inputs}


def train(model: torch.nn.Module, batch: dict, steps: int = 100, lr: float = 2e-2):
    """Full-batch Adam on MSE; returns (loss before, loss after) in eval mode."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return torch.nn.functional.mse_loss(model(**inputs(model, batch)), batch["y"]).item()

    before = eval_loss()
    for _ in range(steps):
        model.train()
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(**inputs(model, batch)), batch["y"]).backward()
        opt.step()
    return before, eval_loss()


CASES = {
    "lstm_12": ({"hidden": 16}, 0),
    "lstm_12_gru": ({"hidden": 16, "cell": "gru"}, 0),
    "lstm_front": ({"hidden": 16, "emb_dim": D, "cam_proj": 8, "cam_hidden": 8}, 1),
    "lstm_all": ({"hidden": 16, "emb_dim": D, "cam_proj": 8, "cam_hidden": 8}, 5),
    "nn": ({}, 0),
    "cnn": ({"embed_dim": 16, "channels": [8, 16]}, 0),
    "nn_cnn": ({"embed_dim": 16, "channels": [8, 16]}, 0),
}


def build(case: str, k: int = 2) -> torch.nn.Module:
    args, _ = CASES[case]
    torch.manual_seed(0)
    return build_model(case.removesuffix("_gru"), n_targets=k, **args)


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_loss_falls(case):
    model = build(case)
    before, after = train(model, make_batch(n_cameras=CASES[case][1], uses=model.inputs))
    assert after < 0.5 * before, (before, after)


@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("case", CASES)
def test_output_shape(case, k):
    model = build(case, k).eval()
    out = model(**inputs(model, make_batch(k, n_cameras=CASES[case][1])))
    assert out.shape == (B, P, k)


@pytest.mark.parametrize("case", ["lstm_12", "lstm_12_gru", "lstm_front"])
def test_the_first_steps_alone_are_the_full_forwards(case):
    """A simulation asks for the first step alone: the decoder then runs one step, and what it
    gives is the full forward's first step (with the highway, whose map is cut alike)."""
    args, n_cameras = CASES[case]
    torch.manual_seed(0)
    model = build_model(case.removesuffix("_gru"), n_targets=2, highway=True, n_obs=T,
                        n_features=F, **args).eval()  # fmt: skip
    torch.nn.init.normal_(model.highway.linear.weight)  # not the zero a fit starts from
    batch = inputs(model, make_batch(2, n_cameras=n_cameras))
    with torch.no_grad():
        full = model(**batch)
        for steps in (1, 3, P):
            part = model(**batch, steps=steps)
            assert part.shape == (B, steps, 2)
            torch.testing.assert_close(part, full[:, :steps], rtol=1e-6, atol=1e-6)
        for bad in (0, P + 1):
            with pytest.raises(ValueError, match="steps must be in"):
                model(**batch, steps=bad)


def test_gru_option_builds_grus_everywhere():
    model = build_model("lstm_all", cell="gru", emb_dim=D, hidden=16)
    grus = [m for m in model.modules() if isinstance(m, torch.nn.GRU)]
    assert len(grus) == 2 + 5  # numeric encoder, decoder, one per camera
    assert not any(isinstance(m, torch.nn.LSTM) for m in model.modules())
    with pytest.raises(ValueError, match="cell"):
        Seq2Seq(cell="rnn")


def test_default_sizes_are_the_papers():
    model = build_model("lstm_12")
    assert isinstance(model.encoder, torch.nn.LSTM) and model.encoder.hidden_size == 128
    assert model.decoder.hidden_size == 128 and model.arch["n_features"] == 12
    nn_model = build_model("nn")
    widths = [m.out_features for m in nn_model.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [8, 4, P * 2]


def test_each_camera_has_its_own_channel():
    model = build("lstm_all").eval()
    batch = make_batch(n_cameras=5)
    base = model(batch["x"], batch["emb"])
    for c in range(5):
        emb = batch["emb"].clone()
        emb[:, :, c] += 1.0
        assert not torch.allclose(model(batch["x"], emb), base), f"camera {c} is ignored"
    params = [{id(p) for p in enc.parameters()} for enc in model.cameras]
    assert all(not (a & b) for i, a in enumerate(params) for b in params[i + 1 :])


def test_camera_inputs_are_checked():
    front, plain = build("lstm_front"), build("lstm_12")
    batch = make_batch(n_cameras=5)
    with pytest.raises(ValueError, match="emb must be"):
        front(batch["x"], batch["emb"])  # 5 cameras into a FRONT-only model
    with pytest.raises(ValueError, match="pass emb"):
        front(batch["x"])
    with pytest.raises(ValueError, match="no camera"):
        plain(batch["x"], batch["emb"])
    assert front.inputs == ("x", "emb") and plain.inputs == ("x",)


def test_nn_reads_last_frame_or_window():
    x = torch.randn(4, T, F)
    last = build_model("nn").eval()
    earlier_changed = x.clone()
    earlier_changed[:, :-1] = 0.0
    assert torch.equal(last(x), last(earlier_changed))  # the paper's NN: one frame
    window = build_model("nn", window=True).eval()
    assert not torch.allclose(window(x), window(earlier_changed))


def test_build_model_rejects_bad_arguments():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("transformer")
    with pytest.raises(ValueError, match="fixes"):
        build_model("lstm_front", n_cameras=5)
    with pytest.raises(ValueError, match="unknown arguments"):
        build_model("nn", hiden=(8, 4))


def test_cnn_encoder_is_separable_and_embeds():
    cnn = build("cnn")
    train(cnn, make_batch(), steps=3)  # moves batch-norm running stats off their defaults
    cnn.train()
    img = make_batch()["img"]
    emb = cnn.encoder.embed(img)  # (B, D)
    assert emb.shape == (B, 16) and cnn.training  # embed leaves the caller's mode alone
    assert torch.allclose(emb, cnn.encoder.embed(img.float() / 255.0))
    # Saved alone under its own name, it rebuilds and embeds identically.
    encoder = build_model("cnn_encoder", embed_dim=16, channels=[8, 16])
    encoder.load_state_dict(cnn.encoder.state_dict())
    assert torch.equal(encoder.embed(img), emb)
    assert isinstance(cnn.encoder, CNNEncoder)


@pytest.mark.parametrize("pool", ["avg", "max", "avgmax"])
def test_cnn_encoder_pooling_options(pool):
    encoder = build_model("cnn_encoder", embed_dim=16, channels=[8, 16], pool=pool)
    assert encoder.arch["pool"] == pool
    img = torch.zeros(2, 3, 24, 36, dtype=torch.uint8)
    img[0, 0, 10:12, 17:19] = 255  # a 2x2 red dot, a brake light's size at low resolution
    assert encoder.embed(img).shape == (2, 16)
    if pool != "avg":  # global max pooling keeps a small bright spot out of the average
        pooled = encoder.conv(img.float() / 255.0)
        assert not torch.allclose(pooled[0], pooled[1])
    # an old checkpoint's arch (no "pool") rebuilds the average pooling it was trained with
    assert build_model("cnn_encoder", embed_dim=16, channels=[8, 16]).arch["pool"] == "avg"
    with pytest.raises(ValueError, match="pool"):
        build_model("cnn_encoder", pool="median")


@pytest.mark.parametrize("case", CASES)
def test_checkpoint_round_trip(case, tmp_path):
    model = build(case)
    batch = make_batch(n_cameras=CASES[case][1])
    train(model, batch, steps=3)
    norm = Normalizer().fit(batch["x"])
    meta = {"recipe": "corrected", "features": ["vx"] * F, "dataset_id": "ds1", "code": "abc"}
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, None, {"x": norm}, meta)
    loaded, norms, loaded_meta = load_checkpoint(path)
    assert type(loaded) is type(model) and loaded.arch == model.arch and not loaded.training
    model.eval()
    with torch.no_grad():
        assert torch.equal(loaded(**inputs(loaded, batch)), model(**inputs(model, batch)))
    assert loaded_meta == meta
    np.testing.assert_array_equal(norms["x"].mean, norm.mean)


def test_checkpoint_rejects_an_arch_that_does_not_rebuild(tmp_path):
    model = build("lstm_12")
    with pytest.raises(ValueError, match="does not rebuild"):
        save_checkpoint(tmp_path / "m.pt", model, model.arch | {"hidden": 32})
    with pytest.raises(TypeError, match="JSON"):
        save_checkpoint(tmp_path / "m.pt", model, meta={"when": object()})


def test_normalizer_fit_transform_and_state():
    rng = np.random.default_rng(0)
    x = rng.normal([1.0, -5.0, 0.0], [2.0, 0.5, 1.0], size=(200, T, 3)).astype(np.float32)
    x[..., 2] = 7.0  # a constant feature: std floored to 1, no division by zero
    norm = Normalizer().fit(x)
    z = norm.transform(x)
    assert z.dtype == np.float32 and z.shape == x.shape
    np.testing.assert_allclose(z[..., :2].reshape(-1, 2).mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z[..., :2].reshape(-1, 2).std(0), 1.0, atol=1e-4)
    np.testing.assert_array_equal(z[..., 2], 0.0)
    np.testing.assert_allclose(norm.inverse_transform(z), x, atol=1e-5)
    zt = norm.transform(torch.from_numpy(x))
    assert isinstance(zt, torch.Tensor)
    np.testing.assert_allclose(zt.numpy(), z, atol=1e-6)
    again = Normalizer.from_state_dict(norm.state_dict())
    np.testing.assert_array_equal(again.transform(x), z)


def test_normalizer_rejects_bad_input():
    with pytest.raises(RuntimeError, match="not fitted"):
        Normalizer().transform(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        Normalizer().fit(np.array([[1.0, np.nan], [2.0, 3.0]]))
    norm = Normalizer().fit(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="features"):
        norm.transform(np.zeros((4, 2), np.float32))


def test_camera_dropout_acts_in_training_only_and_keeps_the_state_dict():
    plain = build_model("lstm_front", emb_dim=8, cam_proj=4, cam_hidden=4, hidden=8)
    torch.manual_seed(0)
    drop = build_model("lstm_front", emb_dim=8, cam_proj=4, cam_hidden=4, hidden=8,
                       cam_dropout=0.5)  # fmt: skip
    assert plain.state_dict().keys() == drop.state_dict().keys()  # old checkpoints load
    drop.load_state_dict(plain.state_dict())
    x, emb = torch.randn(3, 10, 12), torch.randn(3, 10, 1, 8)
    drop.eval(), plain.eval()
    assert torch.equal(drop(x, emb), plain(x, emb))
    drop.train()
    assert not torch.equal(drop(x, emb), plain(x, emb))
