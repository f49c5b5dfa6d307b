"""avo-xai: explainability and attribution for learned visual odometry."""

__version__ = "0.1.0"
