"""caril-hub: dataset cards rendered from a dataset's own numbers (the jinja template beside them), push to
and pull from the Hugging Face Hub."""
