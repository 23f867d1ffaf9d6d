"""Pyramid VAE over p2voxel pivot-token blocks (paper §3.3, appendix D; SPEC §7).

The pieces, in data-flow order:

- :mod:`p2v_vae.blocks` reads ``.p2v`` token files and cuts them into macro-block tensors
  (``4 x R^3``: pivot offset inside its voxel and sign), the exact twin of the Rust crate
  ``p2v-vae``'s ``blocks`` module;
- :mod:`p2v_vae.dataset` indexes a set of token files per pyramid stage and draws block batches;
- :mod:`p2v_vae.model` is the network of the paper's tables 7-8 with configurable widths;
- :mod:`p2v_vae.losses` is the objective of appendix D;
- :mod:`p2v_vae.train` trains it (stage sampling 5:3:2, AdamW + cosine, DDP through torchrun);
- :mod:`p2v_vae.export` writes the ONNX encoder/decoder per stage and the Rust test vectors.
"""

__version__ = "0.1.0"
