"""siamdepth models: pure PyTorch networks, differentiable warp, losses and SSIM (no file I/O)."""
from models.autoencoder import Autoencoder, AutoencoderConfig
from models.stereo import StereoNet, StereoNetConfig, StereoOutput, num_params

__all__ = ["Autoencoder", "AutoencoderConfig", "StereoNet", "StereoNetConfig", "StereoOutput", "num_params"]
