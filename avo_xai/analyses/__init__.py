"""Analyses built on the attribution engine: saliency, loss traces, salient-category consistency
and the moving-object share."""
