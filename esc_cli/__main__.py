from esc_cli.cli import main

main()
