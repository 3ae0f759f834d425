def random_prior_checkpoint(path, max_lanes: int):
    """Save a random-init debug prior (`max_lanes` lanes) as a Lightning checkpoint at `path`; return the path."""
    import lightning as L

    from topogpt.lightning import PretrainModule

    module = PretrainModule("topogpt-debug", tokenizer=dict(max_lanes=max_lanes))
    trainer = L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path
