"""Grid files: parsing, validating and expanding a grid (`spec`), its evaluate keys and limits (`keys`),
configuration labels (`labels`), a fine-tuned run's start (`init_from`), runs and evaluations added to
an experiment (`additions`), and the dry run's price (`estimate`, from `calibration`'s measured rates)."""
