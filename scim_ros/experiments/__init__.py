"""The main job and the comparison study as libraries: the demo (``demo``: synthetic scene -> bag -> node graph
-> pseudo-labels -> fine-tuning -> evaluation), the benchmark (``benchmark`` with its settings, report and
pictures), clusterings compiled with SCIM's rules (``compile_clusters``), discovery's objective against the truth
(``objective_truth``) and the tables and pictures they share (``reporting``)."""
