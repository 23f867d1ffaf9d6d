"""Checkpoint -> ONNX model folder that the Rust CLI runs (``p2v vae ... --model DIR``).

Output files:

- ``encoder_R.onnx`` per stage R: input ``blocks`` f32 ``[N, 4, R, R, R]`` -> outputs ``mean`` and
  ``logvar`` f32 ``[N, C_z, 4, 4, 4]``;
- ``decoder_R.onnx``: input ``latents`` f32 ``[N, C_z, 4, 4, 4]`` -> output ``prediction`` f32
  ``[N, 6, R, R, R]`` (offsets, then logits of the sign classes -1, 0, +1);
- ``weights.bin``: every weight tensor once; the graphs of all stages refer to it (ONNX external
  data, resolved relative to the graph file), so the weights the stages share are stored once;
- ``model.json``: format, stages and their files, latent shape, the network and training
  configuration;
- optionally ``test_vectors.safetensors`` + ``test_tokens.p2v``: a multi-level token file, its
  blocks as cut here (sparse, all blocks) and, for the first block of each stage, the dense
  input and PyTorch's mean, log-variance and decoder prediction; the Rust tests compare the
  Rust cut and ONNX Runtime's outputs with these.

The batch dimension N is dynamic. Opset 18: LayerNorm becomes ``LayerNormalization``, the
nearest x2 upsampling ``Resize``. One pair of graphs per stage keeps each graph free of control
flow.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from safetensors.numpy import save_file

from .blocks import cut_blocks, read_tokens
from .model import LATENT_RES, PyramidVAE
from .synthetic import pyramid_sphere

#: ONNX opset of the exported graphs.
OPSET = 18
#: Format version of ``model.json``, checked by the Rust reader.
MODEL_FORMAT_VERSION = 1
#: The shared weight file, and the alignment of each tensor in it (bytes).
WEIGHTS_FILE = "weights.bin"
WEIGHT_ALIGN = 64


class _EncoderAt(torch.nn.Module):
    def __init__(self, model: PyramidVAE, res: int):
        super().__init__()
        self.model, self.res = model, res

    def forward(self, blocks):
        return self.model.encode(blocks, self.res)


class _DecoderAt(torch.nn.Module):
    def __init__(self, model: PyramidVAE, res: int):
        super().__init__()
        self.model, self.res = model, res

    def forward(self, latents):
        return self.model.decode(latents, self.res)


def _export(module: torch.nn.Module, example: torch.Tensor, path: Path, input_name: str, output_names: list[str]):
    # The TorchScript exporter (dynamo=False): the same operators as the dynamo exporter here,
    # in about a tenth of its time (2 s instead of 30 s per graph on 2 cores).
    module.eval()
    with warnings.catch_warnings():
        # The TorchScript exporter warns that it is deprecated; it is chosen on purpose.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            (example,),
            str(path),
            input_names=[input_name],
            output_names=output_names,
            opset_version=OPSET,
            dynamo=False,
            dynamic_axes={name: {0: "blocks"} for name in [input_name, *output_names]},
        )


def share_weights(folder: Path, graphs: list[str]) -> None:
    """Moves the initializers of ``graphs`` (files in ``folder``) into one ``weights.bin``, each
    distinct tensor once (by content), and points the graphs at it."""
    blob = bytearray()
    where: dict[bytes, tuple[int, int]] = {}
    models = [onnx.load(str(folder / g)) for g in graphs]
    for m in models:
        for t in m.graph.initializer:
            raw = onnx.numpy_helper.to_array(t).tobytes()
            key = hashlib.sha256(raw + str(t.data_type).encode() + str(list(t.dims)).encode()).digest()
            if key not in where:
                blob.extend(b"\0" * (-len(blob) % WEIGHT_ALIGN))
                where[key] = (len(blob), len(raw))
                blob.extend(raw)
            offset, length = where[key]
            t.ClearField("raw_data")
            for field in ("float_data", "int32_data", "int64_data", "double_data"):
                t.ClearField(field)
            del t.external_data[:]
            for k, v in (("location", WEIGHTS_FILE), ("offset", str(offset)), ("length", str(length))):
                entry = t.external_data.add()
                entry.key, entry.value = k, v
            t.data_location = onnx.TensorProto.EXTERNAL
    (folder / WEIGHTS_FILE).write_bytes(bytes(blob))
    for g, m in zip(graphs, models):
        onnx.save(m, str(folder / g))


def export_model(model: PyramidVAE, out: str | Path, stages: list[int], info: dict | None = None) -> Path:
    """Writes the ONNX files and ``model.json`` of ``model`` for ``stages`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model.eval().to(memory_format=torch.contiguous_format)
    cz = model.cfg.latent_channels
    files = {}
    with torch.no_grad():
        for r in stages:
            enc, dec = f"encoder_{r}.onnx", f"decoder_{r}.onnx"
            _export(_EncoderAt(model, r), torch.zeros(2, 4, r, r, r), out / enc, "blocks", ["mean", "logvar"])
            _export(_DecoderAt(model, r), torch.zeros(2, cz, LATENT_RES, LATENT_RES, LATENT_RES), out / dec, "latents", ["prediction"])
            files[str(r)] = {"encoder": enc, "decoder": dec}
    share_weights(out, [f for pair in files.values() for f in pair.values()])
    meta = {
        "format": "p2v-vae",
        "version": MODEL_FORMAT_VERSION,
        "opset": OPSET,
        "latent_channels": cz,
        "latent_res": LATENT_RES,
        "stages": files,
        "model": model.cfg.to_dict(),
        **(info or {}),
    }
    (out / "model.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


def exported_weights(folder: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """The network configuration (``model.json``'s ``model``) and the weights of an exported model
    folder, by parameter name: what its graphs hold, i.e. the trunk and the branches and heads of
    its stages only (a stage-8 export has no ``inputs.32`` or ``heads.32``)."""
    folder = Path(folder)
    meta = json.loads((folder / "model.json").read_text())
    weights: dict[str, torch.Tensor] = {}
    for files in meta["stages"].values():
        for graph in files.values():
            for t in onnx.load(str(folder / graph)).graph.initializer:
                # The exporter names each initializer after the wrapped module's parameter.
                if t.name.startswith("model."):
                    weights[t.name.removeprefix("model.")] = torch.from_numpy(onnx.numpy_helper.to_array(t).copy())
    return meta["model"], weights


def write_test_vectors(
    model: PyramidVAE, out: str | Path, stages: list[int], tokens_path: str | Path | None = None
) -> Path:
    """Writes ``test_tokens.p2v`` (the given file, or the synthetic multi-level sphere) and
    ``test_vectors.safetensors`` into ``out``, model outputs for ``stages``; see the module docs."""
    out = Path(out)
    dst = out / "test_tokens.p2v"
    if tokens_path is None:
        pyramid_sphere(dst)
    elif Path(tokens_path).resolve() != dst.resolve():
        shutil.copyfile(tokens_path, dst)
    blocks = cut_blocks(read_tokens(dst))
    tensors = {
        "cut_index": blocks.index,
        "cut_level": blocks.level,
        "cut_start": blocks.start,
        "cut_local": blocks.local,
        "cut_offsets": blocks.offsets,
        "cut_signs": blocks.signs,
    }
    model = model.eval().to(memory_format=torch.contiguous_format)
    with torch.no_grad():
        for r in sorted(set(blocks.res.tolist()) & set(stages)):
            which = blocks.with_res(r)[:1]
            x = blocks.dense(which)
            mean, logvar = model.encode(torch.from_numpy(x), r)
            tensors[f"block_ids_{r}"] = which.astype(np.int64)
            tensors[f"blocks_{r}"] = x
            tensors[f"mean_{r}"] = mean.numpy()
            tensors[f"logvar_{r}"] = logvar.numpy()
            tensors[f"prediction_{r}"] = model.decode(mean, r).numpy()
    path = out / "test_vectors.safetensors"
    save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, str(path))
    return path
