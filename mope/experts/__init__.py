"""SAC experts per scenario (TorchRL) and the expert datasets they produce."""
