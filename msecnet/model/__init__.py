"""The MSECNet network, its configuration and its training loss."""
from .loss import normal_loss
from .msecnet import MSECNet, MSECNetConfig

__all__ = ["MSECNet", "MSECNetConfig", "normal_loss"]
