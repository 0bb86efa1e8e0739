"""Runtime motion classification: the numpy SVM decision and the paper's queue rule."""
