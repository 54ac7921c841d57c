"""One module per CLI verb: ``configure(parser)`` adds its options, ``run(args)`` runs it."""
