"""Where ingested surveys and masks live: Parquet catalogues (``parquet``) and the Zarr mask
store (``masks``), both under the catalogue's ``storage.root`` (a path or fsspec URL)."""
