"""The pipeline runner: the stage records and their runner, the batch run, the command line."""
