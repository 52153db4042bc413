"""Paper steps 4 and 5, discovery: what the mapper keeps of the stream (``frame_buffer``), observations
subsampled from the trajectory (``samples``), their descriptors
(``descriptors``), the weighted fusion of descriptor distances (``distance``) and its sparse graph (``graph``),
HDBSCAN on it (``hdbscan``), the Gaussian-process search of weights and clustering parameters (``search``), the
pseudo-labels compiled from clusters and confident predictions (``pseudolabels``), and the whole step on a
recorded trajectory (``pipeline``)."""
