"""Paper step 1, perception: the segmentation network (``segmentation``), its per-pixel uncertainty
(``uncertainty``), the precision it runs at on this CPU (``precision``) and the manifest that every checkpoint
load verifies (``manifest``)."""
