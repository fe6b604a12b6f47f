from singref6d_jax.cli import main

raise SystemExit(main())
