from stitch_jax.cli import main

main()
