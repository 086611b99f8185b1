"""PyTorch reference of the R2-Diff denoiser: config, network, training, prediction and export."""
