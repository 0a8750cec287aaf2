"""The torch side: the MTP network (MobileNetV2 + head), the MTP loss, training (alone or under torchrun) and probability calibration."""
