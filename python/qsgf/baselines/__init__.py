"""The paper's baselines behind the same encoder interface and `qsgf pretrain` (method = ...):
CNN-AE (`cnn_ae`), CURL (`curl`), NeRF-RL and SNeRL (`nerf`), GSRL (`gsrl`). Every method
shares the multi-view encoder Omega of `qsgf.model.encoder`, so that a comparison isolates the
pretraining objective (the registry: qsgf.pretraining.methods)."""
