"""Reports: self-contained HTML (jinja2, images embedded) and PNG figure sheets."""
