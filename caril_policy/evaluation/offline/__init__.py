"""Offline: the policies on labelled frames (the test split, shifted sets, the validation set), their
classification report, calibration and uncertainty quality; caril-calibrate."""
