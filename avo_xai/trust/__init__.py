"""Trust checks: is a saliency map faithful to the model?"""
