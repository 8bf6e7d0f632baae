"""Visual and text encoders.

- ``vision.build_vision_encoder("cnn" | "vit", ...)``: trainable token encoders (``cnn.py``, ``vit.py``)
- ``frozen.load_frozen_encoder(id)``: frozen encoders for the feature cache and evaluation
  (``patch<K>``, ``cnn-random``, ``vit-mae:<folder>``, ``resnet18:<file>``); ``ids``: that id grammar,
  torch-free, for configs to check an id where they are built
- ``mae``: ``prism pretrain-encoder``, masked-autoencoder pretraining of the ViT
- ``weights``: safe loading of local torchvision/timm/safetensors weights (never unpickles code)
- ``text``: instruction embeddings (bundled MiniLM, hashing fallback)
"""
