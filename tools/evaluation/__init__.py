"""imloc.tools.evaluation: pose errors, recall and the results files of localization runs."""
