from nanocal.cli import main

main()
