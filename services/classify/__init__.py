"""Classify: the motion classifier, queues and motion coupling (paper section 5)."""
