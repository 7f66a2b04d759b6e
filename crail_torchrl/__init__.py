"""crail_torchrl: CRAIL and CLIS (Uchibe 2018) as TorchRL components."""
__version__ = "0.1.0"
