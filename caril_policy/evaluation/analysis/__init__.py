"""Analysis: intervals, paired tests and multiplicity adjustment of the trials (statistics), and each
checkpoint's results assembled from the offline and closed-loop stages."""
