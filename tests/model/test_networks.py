"""The networks: shapes, the exact boundary condition, the frozen text encoder, and that the
condition really depends on the prompt."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.encoding import GRASP_VECTOR_SIZE
from core.schedule import NoiseSchedule
from model.networks import LLGD, ModelConfig, sinusoidal_2d, time_embedding
from model.text import TextEncoder, TextFeatures, load_tokenizer, padded_length, tokenize

TINY = dict(input_size=64, width=8, dim=32, heads=2, fusion_layers=1, condition_dim=32, hidden=32, local_grid=3)


@pytest.fixture(scope="module")
def text() -> TextFeatures:
    return TextFeatures()


def tiny(**overrides) -> LLGD:
    torch.manual_seed(0)
    return LLGD(ModelConfig(**(TINY | overrides)), NoiseSchedule()).eval()


def test_text_encoder_is_the_real_frozen_minilm(text):
    enc = text.encoder
    assert sum(p.numel() for p in enc.parameters()) > 22_000_000
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.model.bert.training  # dropout stays off (the MiniLM tower wraps model.text.TextEncoder)
    ids, mask = tokenize(load_tokenizer(), ["grasp the red mug", "pick up the knife by its handle please"])
    assert ids[0, 0].item() == 101 and mask.shape == ids.shape  # [CLS] first, padded batch
    feats = enc(ids, mask)
    assert feats.shape == (2, ids.shape[1], 384)


def test_text_features_are_cached_and_padded(text):
    feats, mask = text.batch(["grasp the mug", "grasp the red mug by the handle"])
    assert feats.shape[1] == padded_length(int(mask.sum(1).max())) and feats.shape[1] % 8 == 0
    assert mask[0].sum() < mask[1].sum()
    again, _ = text.batch(["grasp the mug"])
    assert torch.equal(again[0, : int(mask[0].sum())], feats[0, : int(mask[0].sum())])


def test_tokenizer_truncates_long_prompts():
    ids, _ = tokenize(load_tokenizer(12), ["grasp " * 100])
    assert ids.shape[1] == 12


@pytest.mark.parametrize("encoder", ["cnn", "vit"])
def test_shapes(encoder, text):
    model = tiny(encoder=encoder, vit_patch=8, vit_depth=1)
    feats, mask = text.batch(["grasp the mug", "grab the blue ball"])
    y, presence, logits = model.encoder(torch.randn(2, 3, 64, 64), feats, mask)
    assert y.shape == (2, model.encoder.condition_size) and presence.shape == (2,)
    assert logits.shape == (2, (64 // model.encoder.image.stride) ** 2)
    x = torch.randn(2, GRASP_VECTOR_SIZE)
    t = torch.tensor([1000.0, 37.0])
    assert model.consistency(x, t, y).shape == (2, GRASP_VECTOR_SIZE)
    assert model.score(x, t, y).shape == (2, GRASP_VECTOR_SIZE)


@pytest.mark.parametrize("coords, film, refine", [(True, False, False), (False, False, False), (True, True, False), (True, True, True)])
def test_boundary_condition_holds_exactly(coords, film, refine):
    """f_θ(x, ε, y) == x to the last bit, whatever x and y (c_skip(ε) = 1, c_out(ε) = 0)."""
    model = tiny(coords=coords, film=film, refine=refine)
    y = torch.randn(5, model.encoder.condition_size) * 3
    x = torch.randn(5, GRASP_VECTOR_SIZE) * 2
    eps = torch.full((5,), model.schedule.eps)
    assert torch.equal(model.consistency(x, eps, y), x)
    assert not torch.equal(model.consistency(x, eps + 5, y), x)


def test_condition_depends_on_the_prompt(text):
    model = tiny()
    feats, mask = text.batch(["grasp the red mug", "grasp the blue knife by its handle"])
    image = torch.randn(1, 3, 64, 64).repeat(2, 1, 1, 1)
    y, _, logits = model.encoder(image, feats, mask)
    assert not torch.allclose(y[0], y[1]) and not torch.allclose(logits[0], logits[1])


def test_padding_does_not_change_the_condition(text):
    """Padded text tokens are masked out: a prompt alone and in a batch with a longer one
    give the same condition."""
    model = tiny()
    image = torch.randn(1, 3, 64, 64)
    alone = model.encoder(image, *text.batch(["grasp the mug"]))[0]
    feats, mask = text.batch(["grasp the mug", "pick up the green bottle by its neck next to the ball please"])
    batched = model.encoder(image.repeat(2, 1, 1, 1), feats, mask)[0][:1]
    assert torch.allclose(alone, batched, atol=1e-5)


def test_positions_are_distinct():
    pe = sinusoidal_2d(16, 16, 32)
    assert pe.shape == (256, 32)
    d = torch.cdist(pe, pe) + torch.eye(256) * 10
    assert d.min() > 1e-3


def test_regression_baseline_shares_the_encoder():
    model = LLGD(ModelConfig(**TINY), NoiseSchedule(), objective="regression")
    y = torch.randn(3, model.encoder.condition_size)
    assert model.regression(y).shape == (3, GRASP_VECTOR_SIZE)
    assert not hasattr(model, "consistency")
    with pytest.raises(ValueError, match="objective"):
        LLGD(ModelConfig(**TINY), NoiseSchedule(), objective="diffusion")


@pytest.mark.parametrize("coords, film", [(True, False), (False, False), (True, True)])
def test_one_shared_time_and_condition_row_is_the_same_as_it_repeated(coords, film):
    """x_t (B, G) with t (1,) and y (1, D) broadcast: what the service's K hypotheses of one
    request run; the first head layer's three column blocks equal it on the concatenation."""
    model = tiny(coords=coords, film=film).eval()
    if film:  # away from its zero initialisation, so that γ(y) is not 0
        for net in (model.consistency.F, model.score.net):
            torch.nn.init.normal_(net.film.weight, std=0.3), torch.nn.init.normal_(net.film.bias, std=0.3)
    y = torch.randn(1, model.encoder.condition_size)
    x = torch.randn(7, GRASP_VECTOR_SIZE)
    t = torch.tensor([420.0])
    with torch.no_grad():
        for net in (model.consistency, model.score):
            assert torch.allclose(net(x, t, y), net(x, t.expand(7), y.expand(7, -1)), atol=1e-6)
        mlp = model.consistency.F
        x_features = mlp.x_net(x) * (1 + mlp.film(mlp.y_net(y))) if film else mlp.x_net(x)
        feats = torch.cat([x_features, mlp.t_net(time_embedding(t.expand(7), 64, mlp.T)), mlp.y_net(y.expand(7, -1))], -1)
        assert torch.allclose(mlp(x, t, y), mlp.head(feats), atol=1e-6)


def test_film_starts_as_the_plain_mlp_and_then_makes_y_scale_x_t():
    plain, film = tiny(film=False), tiny(film=True)
    missing = film.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == sorted(f"{n}.film.{p}" for n in ("score.net", "consistency.F") for p in ("weight", "bias"))
    y = torch.randn(3, plain.encoder.condition_size)
    x, t = torch.randn(3, GRASP_VECTOR_SIZE), torch.tensor([900.0, 300.0, 20.0])
    with torch.no_grad():
        assert torch.equal(film.consistency(x, t, y), plain.consistency(x, t, y))  # γ = 0 at initialisation
        torch.nn.init.normal_(film.consistency.F.film.weight, std=0.3)
        assert not torch.allclose(film.consistency(x, t, y), plain.consistency(x, t, y))


def test_score_network_scales_like_a_score():
    """s = -ε̂ / sqrt(1 - α_t): the same ε̂ gives a larger score at small t."""
    model = tiny()
    y = torch.zeros(2, model.encoder.condition_size)
    x = torch.zeros(2, GRASP_VECTOR_SIZE)
    s = model.score(x, torch.tensor([2.0, 900.0]), y)
    eps_hat = model.score.net(x, torch.tensor([2.0, 900.0]), y)
    alpha = model.schedule.alpha(torch.tensor([2.0, 900.0]))
    assert torch.allclose(s, -eps_hat / (1 - alpha).sqrt()[:, None], rtol=1e-5)
    assert np.isfinite(s.detach().numpy()).all()


def _randomise(linear: torch.nn.Linear) -> None:
    """Away from the zero initialisation; the bias stays 0, so a window of zeros adds 0."""
    torch.nn.init.normal_(linear.weight, std=0.3)


def test_refine_starts_unchanged_and_reads_the_map_where_x_t_lies(text):
    """``refine`` adds a map to y and a zero-initialised branch to F_θ: a model without it,
    loaded into one with it, gives the same f_θ; once trained, f_θ at a small t depends on
    the map around x_t's centre, and at T (x_T / sqrt(α_T) far outside the image) not."""
    plain, refined = tiny(), tiny(refine=True, refine_channels=4)
    missing = refined.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["consistency.refine_in.bias", "consistency.refine_in.weight",
                               "encoder.refine_proj.bias", "encoder.refine_proj.weight"]
    enc = refined.encoder
    assert enc.condition_size == enc.vector_size + 4 * (64 // 4) ** 2
    feats, mask = text.batch(["grasp the mug", "grasp the knife"])
    image = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        y_plain, y = plain.encoder(image, feats, mask)[0], refined.encoder(image, feats, mask)[0]
        assert torch.equal(y[:, : enc.vector_size], y_plain)
        x = torch.rand(2, GRASP_VECTOR_SIZE) - 0.5  # centres inside the image
        small, big = torch.tensor([20.0, 20.0]), torch.tensor([1000.0, 1000.0])
        for t in (small, big):
            assert torch.equal(refined.consistency(x, t, y), plain.consistency(x, t, y_plain))
        _randomise(refined.consistency.refine_in)
        assert not torch.allclose(refined.consistency(x, small, y), plain.consistency(x, small, y_plain))
        x_far = x.clone()
        x_far[:, :2] = x_far[:, :2].sign() * 0.2 + x_far[:, :2]  # |centre| >= 0.2: / sqrt(α_T) = 0.007 is outside
        assert torch.allclose(refined.consistency(x_far, big, y), plain.consistency(x_far, big, y_plain), atol=1e-6)
        # the map matters only near x_t: changing it far from every x_t's window changes nothing
        y_other = y.clone()
        side = enc.map_side
        fmap = y_other[:, enc.vector_size :].reshape(2, 4, side, side)
        fmap[..., : side // 2, :] += 5.0  # the top half (input y < 0)
        x_low = x.clone()
        x_low[:, 1] = 0.7  # every window in the bottom half
        assert torch.allclose(refined.consistency(x_low, small, y_other), refined.consistency(x_low, small, y), atol=1e-6)
        x_high = x_low.clone()
        x_high[:, 1] = -0.7
        assert not torch.allclose(refined.consistency(x_high, small, y_other), refined.consistency(x_high, small, y))


def test_refine_with_one_shared_condition_row_is_the_same_as_it_repeated():
    """The service's K hypotheses share one condition row: each still reads the map at its
    own x_t, the same as with the row repeated, and the same as one row at a time."""
    model = tiny(refine=True, refine_channels=4)
    _randomise(model.consistency.refine_in)
    y = torch.randn(2, model.encoder.condition_size)
    x = torch.rand(6, GRASP_VECTOR_SIZE) - 0.5
    t = torch.tensor([30.0])
    with torch.no_grad():
        per_row = model.consistency(x, t.expand(6), y.repeat_interleave(3, 0))
        for i in range(2):
            assert torch.allclose(model.consistency(x[3 * i : 3 * i + 3], t, y[i : i + 1]), per_row[3 * i : 3 * i + 3], atol=1e-6)


def test_local_window_can_read_the_stride_2_map(text):
    """``local_stride=2``: the local window reads the CNN's first stage (S/2, c channels);
    the ViT has no such map and is refused."""
    fine, half = tiny(), tiny(local_stride=2, local_spacing=2.0)
    assert half.encoder.local_proj.in_features == TINY["width"] * TINY["local_grid"] ** 2
    assert fine.encoder.local_proj.in_features == 2 * TINY["width"] * TINY["local_grid"] ** 2
    feats, mask = text.batch(["grasp the mug"])
    y = half.encoder(torch.randn(1, 3, 64, 64), feats, mask)[0]
    assert y.shape == (1, half.encoder.condition_size)
    with pytest.raises(ValueError, match="local_stride"):
        tiny(encoder="vit", local_stride=2)
    with pytest.raises(ValueError, match="local_stride"):
        tiny(local_stride=3)
