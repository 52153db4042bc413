"""Paper step 6, adaptation: class-incremental fine-tuning on recorded pseudo-labels (``training``) and the
training of the base model on synthetic scenes (``pretrain``)."""
