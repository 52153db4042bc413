"""The paper's evaluation: locked Hungarian matching, mIoU, out IoU and V-measure in one place (``metrics``),
and the baselines it compares against (``baselines``: Nakajima, Uhlemeyer)."""
