"""ONNX export: ONNX Runtime on the exported graphs equals PyTorch on random inputs."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from safetensors.numpy import load_file

from p2v_vae.blocks import cut_blocks, read_tokens
from p2v_vae.export import OPSET, export_model, write_test_vectors
from p2v_vae.model import ModelConfig, PyramidVAE

#: Float32 convolutions summed in another order: outputs of order 1 agree to ~1e-5 (measured
#: up to 1.2e-5 on the 32^3 decoder); 1e-4 leaves room for other CPUs' kernels.
ONNX_TOLERANCE = 1e-4


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(3)
    # Not narrower: a LayerNorm over few channels divides by their spread, which rounding blows
    # up on random inputs (at 32^3, encoder width 2: 4.5e-3, width 4: 3.8e-6; decoder width 4
    # on random latents: 1.5e-4, width 8: within 1e-4).
    model = PyramidVAE(ModelConfig(encoder_widths=(4, 4, 5, 6), decoder_widths=(8, 8, 8, 8), latent_channels=2)).eval()
    out = export_model(model, tmp_path_factory.mktemp("model"), [32, 16, 8])
    return model, out


def test_graphs_use_opset_18_resize_and_shared_weights(exported):
    _, out = exported
    meta = json.loads((out / "model.json").read_text())
    assert meta["format"] == "p2v-vae" and set(meta["stages"]) == {"32", "16", "8"}
    dec = onnx.load(str(out / "decoder_16.onnx"), load_external_data=False)
    ops = {n.op_type for n in dec.graph.node}
    assert "Resize" in ops and "Upsample" not in ops and "LayerNormalization" in ops
    assert max(o.version for o in dec.opset_import if o.domain in ("", "ai.onnx")) == OPSET >= 17
    assert all(t.data_location == onnx.TensorProto.EXTERNAL for t in dec.graph.initializer)
    assert (out / "weights.bin").stat().st_size < 4 * 2 * sum(p.numel() for p in exported[0].parameters())


@pytest.mark.parametrize("res", [32, 16, 8])
@pytest.mark.parametrize("batch", [1, 3])
def test_onnx_runtime_equals_pytorch(exported, res, batch):
    model, out = exported
    rng = np.random.default_rng(res * 10 + batch)
    x = rng.standard_normal((batch, 4, res, res, res)).astype(np.float32)
    z = rng.standard_normal((batch, 2, 4, 4, 4)).astype(np.float32)
    enc = ort.InferenceSession(str(out / f"encoder_{res}.onnx"), providers=["CPUExecutionProvider"])
    dec = ort.InferenceSession(str(out / f"decoder_{res}.onnx"), providers=["CPUExecutionProvider"])
    mean, logvar = enc.run(["mean", "logvar"], {"blocks": x})
    (pred,) = dec.run(["prediction"], {"latents": z})
    with torch.no_grad():
        m_ref, lv_ref = model.encode(torch.from_numpy(x), res)
        p_ref = model.decode(torch.from_numpy(z), res)
    assert pred.shape == (batch, 6, res, res, res)
    np.testing.assert_allclose(mean, m_ref.numpy(), rtol=0, atol=ONNX_TOLERANCE)
    np.testing.assert_allclose(logvar, lv_ref.numpy(), rtol=0, atol=ONNX_TOLERANCE)
    np.testing.assert_allclose(pred, p_ref.numpy(), rtol=0, atol=ONNX_TOLERANCE)


def test_test_vectors_hold_the_cut_and_the_outputs(exported, tmp_path):
    model, _ = exported
    path = write_test_vectors(model, tmp_path, [16, 8])
    v = load_file(str(path))
    blocks = cut_blocks(read_tokens(tmp_path / "test_tokens.p2v"))
    assert np.array_equal(v["cut_start"], blocks.start) and np.array_equal(v["cut_offsets"], blocks.offsets)
    assert "blocks_32" not in v
    for r in (16, 8):
        assert np.array_equal(v[f"blocks_{r}"], blocks.dense(v[f"block_ids_{r}"]))
        with torch.no_grad():
            pred = model.decode(torch.from_numpy(v[f"mean_{r}"]), r).numpy()
        assert np.array_equal(pred, v[f"prediction_{r}"])
