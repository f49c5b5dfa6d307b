"""Statistics over frames: block-bootstrap intervals and paired model differences."""
