"""Reports: MLflow runs of a sweep -> tables, figures and an HTML page; rerun blueprints."""
