"""frontend_model/: the GPC learned front-end (paper section 4.1-4.2, eq. 5-15)."""
