/* omniball reference motor-controller firmware, ATmega2560 (Arduino Mega 2560) main loop.
 *
 * Interrupts move bytes (UART0 ring buffers), count encoder edges and tick the clock; the
 * main loop feeds received bytes to the core, runs its timed work every millisecond and
 * otherwise sleeps in idle mode, so an emulator running this firmware idles its host core. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "../core/omni_ctrl.h"
#include "../core/omni_hal.h"
#include "hal_avr.h"
#include "pins.h"

static omni_ctrl_t ctl;

/* Early, before the C runtime could be stuck: disable a watchdog left on by a WDT reset. */
static uint8_t reset_cause __attribute__((section(".noinit")));
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void) {
    reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

int main(void) {
    hal_init();
    /* Only a plain power-on is clean; watchdog, brown-out and external resets set RESET. */
    uint16_t boot_faults = (reset_cause & (uint8_t)~(1u << BORF)) == (1u << PORF) ? 0u : OMNI_FAULT_RESET;
    omni_ctrl_init(&ctl, OMNI_MOTORS, boot_faults, hal_micros());
    wdt_enable(WDTO_120MS); /* a hung main loop reboots the chip with the outputs off */
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    for (;;) {
        uint8_t b;
        while (hal_uart_read(&b))
            if (omni_ctrl_rx(&ctl, b, hal_micros()))
                PROBE_PORT &= (uint8_t)~(1u << PROBE_BIT); /* the frame is applied/answered */
        if (hal_tick_taken()) {
            omni_ctrl_poll(&ctl, hal_micros());
            wdt_reset();
        }
        cli();
        if (!hal_uart_rx_pending() && !hal_tick_pending()) {
            sleep_enable();
            sei(); /* the instruction after sei runs first: no wake-up is lost */
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
