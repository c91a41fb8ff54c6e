/* Pin map of the reference firmware on the Arduino Mega 2560 (ATmega2560, 16 MHz).
 * This header is the one place the map lives; firmware/README.md repeats it for wiring and
 * firmware/sim/harness.c reads the same registers. Change a row here and rebuild.
 *
 * motor | PWM (20 kHz)      | DIR        | encoder A (ext. int.) | encoder B
 * ------+-------------------+------------+-----------------------+-----------
 *   1   | D11 PB5 OC1A      | D22 PA0    | D2  PE4 INT4          | D26 PA4
 *   2   | D12 PB6 OC1B      | D23 PA1    | D3  PE5 INT5          | D27 PA5
 *   3   | D6  PH3 OC4A      | D24 PA2    | D18 PD3 INT3          | D28 PA6
 *   4   | D7  PH4 OC4B      | D25 PA3    | D19 PD2 INT2          | D29 PA7
 *
 * inputs (active low, internal pull-up): D40 PG1 over-current, D41 PG0 under-voltage.
 * D13 PB7 (the on-board LED): high from a frame's closing delimiter arriving (RX interrupt)
 *   to the frame having been checked and applied (a latency probe; it flickers with traffic).
 * UART0: D0 RX0 / D1 TX0, the USB serial port of the board.
 *
 * PWM: timers 1 and 4 in fast PWM mode 14, TOP = ICRn = 799, no prescaler: 16 MHz / 800 =
 * 20 kHz, 800 steps. Duty 0 disconnects the output compare pin (held low): no 1-tick spike.
 * Encoders: 2x decoding, one count per edge of A, direction from B read in the interrupt.
 * Time: timer 5 in CTC at 1 kHz (prescaler 8, 0.5 us ticks) gives micros() and the tick
 * that wakes the main loop from idle sleep.
 */
#ifndef OMNI_PINS_H
#define OMNI_PINS_H

#define OMNI_MOTORS 4u
#define PWM_TOP 799u

#define DIR_PORT PORTA
#define DIR_DDR DDRA
#define DIR_MASK 0x0Fu          /* PA0..PA3 = DIR of motors 1..4 */
#define ENC_B_PIN PINA
#define ENC_B_SHIFT 4u          /* PA4..PA7 = encoder B of motors 1..4 */

#define FAULT_PIN PING
#define FAULT_PORT PORTG
#define FAULT_OVERCURRENT_BIT 1u   /* PG1 = D40 */
#define FAULT_UNDERVOLTAGE_BIT 0u  /* PG0 = D41 */

#define PROBE_PORT PORTB
#define PROBE_DDR DDRB
#define PROBE_BIT 7u               /* PB7 = D13 */

#endif
