"""Rig calibration from the instruments seen: per-camera extrinsic corrections
(`self_calibration`), their conventions and scores (`corrections`), and the per-frame-set
calibration check (`check`)."""
